"""The truth side: the vehicle as it really is.

:mod:`.plant` steps the true dynamics, engine, IMU and star tracker under actuator commands and
takes the camera, thermal and Lidar frames at the true sensor poses from the sensor server;
:mod:`.vehicle` draws the real vehicle of a run away from the nominal one the flight software
believes; :mod:`.score` judges a touchdown against the truth socket. Flight software sees none
of this: it gets measurements, through the vehicle socket (:mod:`.plant_server`) or the plant's
in-process twin.
"""
