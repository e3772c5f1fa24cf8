"""Paths of the real Ouster data and small helpers shared by the lidar tests."""

from __future__ import annotations

from tests.data_paths import OUSTER_DATA

PCAP = OUSTER_DATA / "OS-1-64_1024x10_fw20.pcap"
REDUCED_JSON = OUSTER_DATA / "OS-1-64_sensor_config_reduced.json"
FULL_JSON = OUSTER_DATA / "2_1_2_os1-991913000010-64.json"
