"""The truth side's link to the sensor server: the four socket clients of one run."""
from __future__ import annotations

from typing import Any

import numpy as np

from scenes.frames import transform_to_pose

from ..client import SensorClient, TruthClient
from ..embedded_server import ServerAddress

CAPTURE_SENSORS = ("camera", "thermal", "lidar")


class SensorLink:
    """The four socket clients of one landing."""

    def __init__(self, address: ServerAddress, token: str | None = None, timeout_s: float = 60.0,
                 client_name: str = "tigerstripe-land", run_seed: int | None = None):
        # run_seed (in every hello): the server keys this run's sensor and prior-map noise by it.
        self.clients: dict[str, Any] = {}
        try:
            for name in CAPTURE_SENSORS:
                host, port = address.endpoints[name]
                self.clients[name] = SensorClient.connect(host, port, client_name, token=token, timeout_s=timeout_s,
                                                          run_seed=run_seed)
            host, port = address.endpoints["truth"]
            self.truth: TruthClient = TruthClient.connect(host, port, client_name, token=token, timeout_s=timeout_s,
                                                          run_seed=run_seed)
        except BaseException:
            self.close()
            raise
        self.models = {name: c.model for name, c in self.clients.items()}

    def capture(self, sensor: str, request_id: int, t_s: float, T_scene_sensor: np.ndarray,
                velocity_m_per_s=None, angular_rate_rad_per_s=None):
        position_m, q = transform_to_pose(T_scene_sensor)
        return self.clients[sensor].capture(request_id, float(t_s), position_m.tolist(), q.tolist(),
                                            velocity_m_per_s=velocity_m_per_s,
                                            angular_rate_rad_per_s=angular_rate_rad_per_s)

    def close(self) -> None:
        for c in list(self.clients.values()) + [getattr(self, "truth", None)]:
            if c is not None:
                try:
                    c.close()
                except OSError:
                    pass
