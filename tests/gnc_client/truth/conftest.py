"""A sensor server on loopback for the truth-side tests: test_small's terrain, built once per module."""
from __future__ import annotations

import warnings

import pytest

from gnc_client.embedded_server import ServerAddress, free_port_block
from scenes.schema import SCENES_DIR, load_scene
from sensor_server.app import build_backends
from sensor_server.daemon import start_in_thread


def small_scene():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")      # test_small sits outside the recommended canyon ranges
        return load_scene(SCENES_DIR / "test_small.toml")


@pytest.fixture(scope="module")
def sensor_server():
    base = free_port_block()
    daemon = start_in_thread(build_backends(small_scene()), base_port=base)
    try:
        yield ServerAddress.from_base(f"127.0.0.1:{base}")
    finally:
        daemon.stop()
