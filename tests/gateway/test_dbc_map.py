"""Mapping validation: errors name the key; another car's DBC works by editing the mapping."""

from __future__ import annotations

import copy
import math

import pytest

from services.gateway.dbc_map import DEFAULT_MAP, GatewayConfigError, compile_mapping, load_dbcs
from services.gateway.decoder import CanDecoder

DBCS = load_dbcs()


def test_default_map_compiles_and_covers_streams():
    streams = compile_mapping(DEFAULT_MAP, DBCS)
    assert set(streams) == {"wheels", "steering", "brakes", "gnss_time", "pps", "correvit", "correvit_info"}
    w = streams["wheels"]
    assert w.protection.counter.name == "WheelSpeeds_Counter"
    assert w.protection.checksum.name == "WheelSpeeds_CRC"
    assert w.roles[0].factor == pytest.approx(2 * math.pi / 60)
    assert streams["correvit"].protection.checksum is None


def _edit(path: tuple, value, delete: bool = False) -> dict:
    m = copy.deepcopy(DEFAULT_MAP)
    node = m
    for k in path[:-1]:
        node = node[k]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return m


@pytest.mark.parametrize(
    ("path", "value", "delete", "key_in_message"),
    [
        (("wheels", "message"), "WheelSpeedz", False, "mapping['wheels']['message']"),
        (("wheels", "signals", "fl"), "WheelSpeed_XX", False, "mapping['wheels']['signals']['fl']"),
        (("wheels", "signals", "fl"), None, True, "mapping['wheels']['signals']['fl']"),
        (("wheels", "signals", "xx"), "WheelSpeed_FL", False, "mapping['wheels']['signals']['xx']"),
        (("wheels", "unit"), "furlongs", False, "mapping['wheels']['unit']"),
        (("correvit", "units", "angle"), "m/s", False, "mapping['correvit']['units']['angle']"),
        (("brakes", "bus"), "can7", False, "mapping['brakes']['bus']"),
        (("steering", "kind"), "banana", False, "mapping['steering']['kind']"),
        (("steering", "colour"), "red", False, "mapping['steering']['colour']"),
        (("steering", "counter"), "Nope", False, "mapping['steering']['counter']"),
        (("steering", "checksum"), "Steering_Angle", False, "mapping['steering']['checksum']"),
        (("wheels2",), {**DEFAULT_MAP["wheels"], "kind": "wheels"}, False, "mapping['wheels2']['message']"),
        (("pps",), 3, False, "mapping['pps']"),
    ],
)
def test_config_errors_name_the_key(path, value, delete, key_in_message):
    with pytest.raises(GatewayConfigError) as err:
        CanDecoder(DBCS, _edit(path, value, delete))
    assert key_in_message in str(err.value)


def test_mapping_must_be_a_table():
    with pytest.raises(GatewayConfigError, match="mapping"):
        compile_mapping(["wheels"], DBCS)


def test_missing_dbc_file_is_a_config_error(tmp_path):
    with pytest.raises(GatewayConfigError, match=r"dbc\['vehicle'\]"):
        load_dbcs({"vehicle": tmp_path / "missing.dbc"})


OTHER_CAR = """VERSION ""
NS_ :
BS_:
BU_: ECU DCU
BO_ 1280 WheelInfo: 8 ECU
 SG_ Alive : 0|8@1+ (1,0) [0|255] "" DCU
 SG_ Omega_LF : 8|16@1- (0.01,0) [-300|300] "rad/s" DCU
 SG_ Omega_RF : 24|16@1- (0.01,0) [-300|300] "rad/s" DCU
 SG_ Omega_LR : 40|12@1+ (0.1,0) [0|400] "km/h" DCU
 SG_ Omega_RR : 52|12@1+ (0.1,0) [0|400] "km/h" DCU
"""


def test_another_cars_dbc_by_config_only(tmp_path):
    path = tmp_path / "other.dbc"
    path.write_text(OTHER_CAR)
    dbcs = load_dbcs({"veh": path})
    mapping = {
        "wheels": {
            "bus": "veh",
            "message": "WheelInfo",
            "counter": "Alive",
            "signals": {"fl": "Omega_LF", "fr": "Omega_RF", "rl": "Omega_LR", "rr": "Omega_RR"},
            # the rear "km/h" unit strings are wrong in that DBC: they are rpm
            "units": {"rl": "rpm", "rr": "rpm"},
        }
    }
    dec = CanDecoder(dbcs, mapping)
    msg = dbcs["veh"].get_message_by_name("WheelInfo")
    data = msg.encode({"Alive": 200, "Omega_LF": 12.34, "Omega_RF": -1.5, "Omega_LR": 100.0, "Omega_RR": 0.3})
    out = dec.decode("veh", 1280, data, 7)
    assert out.stream == "wheels" and out.counter == 200
    rpm = 2 * math.pi / 60
    assert out.fields["omega"] == pytest.approx([12.34, -1.5, 100.0 * rpm, 0.3 * rpm], rel=1e-12)
    with pytest.raises(GatewayConfigError, match=r"mapping\['wheels'\]\['unit'\]"):
        CanDecoder(dbcs, {"wheels": {**mapping["wheels"], "units": {}}})  # km/h is no angular velocity
