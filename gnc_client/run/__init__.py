"""The run machinery: wiring the sensor server, the plant and the flight software; one landing's
tick loop and records (campaigns and reports build on it)."""
