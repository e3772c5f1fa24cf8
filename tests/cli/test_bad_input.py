"""Bad input gives one line, never a traceback: `fsd: <message naming the input>` on stderr and exit code 2.

Each case runs the real CLI in its own process (as a user does) on files made here, in tmp_path.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.conftest import PY, ROOT
from tests.data_paths import OUSTER_DATA, VECTORNAV_DATA

META = OUSTER_DATA / "2_1_2_os1-991913000010-64.json"
PCAP = OUSTER_DATA / "OS-1-64_1024x10_fw20.pcap"
NOISE = bytes(range(256)) * 8 + bytes(reversed(range(256))) * 8  # no capture, track or log format


def _file(tmp: Path, name: str, content: str | bytes) -> str:
    path = tmp / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return str(path)


def _dir(tmp: Path) -> str:
    (tmp / "folder").mkdir()
    return str(tmp / "folder")


def _sim(track: str) -> list[str]:
    return ["sim", "--track", track, "-o", "never.mcap", "--quiet"]


# case id -> argv builder (tmp_path -> (argv, the input the one line must name))
Case = Callable[[Path], tuple[list[str], str]]


def _named(argv_of: Callable[[str], list[str]], make: Callable[[Path], str]) -> Case:
    def case(tmp: Path) -> tuple[list[str], str]:
        path = make(tmp)
        return argv_of(path), path
    return case


def _decode_can(path: str) -> list[str]:
    return ["decode", "can", path]


def _ouster(pcap: str) -> list[str]:
    return ["decode", "ouster", pcap, "--meta", str(META)]


def _meta(meta: str) -> list[str]:
    return ["decode", "ouster", str(PCAP), "--meta", meta]


CASES: dict[str, Case] = {
    "vn300 folder": _named(lambda p: ["decode", "vn300", p], _dir),
    "vn300 text": _named(lambda p: ["decode", "vn300", p], lambda t: _file(t, "vn.bin", "MagX, MagY\n0.1, 0.2\n")),
    "vn300 empty": _named(lambda p: ["decode", "vn300", p], lambda t: _file(t, "vn.bin", b"")),
    "can random blf": _named(_decode_can, lambda t: _file(t, "x.blf", NOISE)),
    "can empty blf": _named(_decode_can, lambda t: _file(t, "x.blf", b"")),
    "can empty asc": _named(_decode_can, lambda t: _file(t, "x.asc", "")),
    "can garbage asc": _named(_decode_can, lambda t: _file(t, "x.asc", "date Mon Jan 1\n 1.0 1 123 Rx d 8 zz\n")),
    "can text dbc": _named(lambda p: ["decode", "can", str(PCAP), "--dbc", p],
                           lambda t: _file(t, "x.dbc", "hello, no DBC here\n")),
    "can bad --channel": lambda t: (["decode", "can", "x.log", "--channel", "can0"], "--channel"),
    "ouster random pcap": _named(_ouster, lambda t: _file(t, "x.pcap", NOISE)),
    "ouster empty pcap": _named(_ouster, lambda t: _file(t, "x.pcap", b"")),
    "ouster meta not json": _named(_meta, lambda t: _file(t, "m.json", '{"lidar_mode": ')),
    "ouster meta wrong json": _named(_meta, lambda t: _file(t, "m.json", '{"lidar_mode": "1024x10"}')),
    "ouster meta folder": _named(_meta, _dir),
    "track missing column": _named(_sim, lambda t: _file(t, "t.csv", "tag,x\nblue,1\nyellow,2\n")),
    "track nan": _named(_sim, lambda t: _file(t, "t.csv", "blue,nan,1\nyellow,0,-1\n")),
    "track two cones": _named(_sim, lambda t: _file(t, "t.csv", "tag,x,y\nblue,0,2\nyellow,0,-2\n")),
    "track not a number": _named(_sim, lambda t: _file(t, "t.csv", "blue,1,one\n")),
    "track header only": _named(_sim, lambda t: _file(t, "t.csv", "tag,x,y,direction\n")),
    "track binary": _named(_sim, lambda t: _file(t, "t.csv", NOISE)),
    "track unknown": lambda t: (_sim("monaco"), "monaco"),
    "sim bad fault": lambda t: (["sim", "--fault", "outage:gnss:soon", "-o", "x.mcap"], "outage:gnss:soon"),
    "config not toml": _named(lambda p: ["sim", "--config", p, "-o", "x.mcap"],
                              lambda t: _file(t, "car.toml", "[vehicle\nmass = \n")),
    "config binary": _named(lambda p: ["sim", "--config", p, "-o", "x.mcap"], lambda t: _file(t, "car.toml", NOISE)),
    "run two cones": _named(lambda p: ["run", "--track", p, "--out-dir", "runs"],
                            lambda t: _file(t, "t.csv", "blue,0,2\nyellow,0,-2\n")),
    "run mission without lidar": lambda t: (["run", "--mission", "acceleration", "--no-lidar", "--out-dir", "runs"],
                                            "--mission"),
    "calibrate bad layout": _named(lambda p: ["calibrate", "lidar", str(PCAP), "--meta", str(META), "--layout", p],
                                   lambda t: _file(t, "layout.csv", "blue,0,x\n")),
    "slam bad map": _named(lambda p: ["slam", "load", p], lambda t: _file(t, "map.json", '{"format": "fsd-cone-map"}')),
    "up unknown service": lambda t: (["up", "wheels"], "wheels"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_and_exit_2(case: str, tmp_path: Path) -> None:
    argv, named = CASES[case](tmp_path)
    env = {k: v for k, v in os.environ.items() if not k.startswith("FSD_")}  # the user's config and endpoint
    res = subprocess.run([PY, "-m", "services.cli.main", *argv], cwd=tmp_path, env={**env, "PYTHONPATH": str(ROOT)},
                         capture_output=True, text=True, timeout=60)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    assert len(lines) == 1 and lines[0].startswith("fsd: "), res.stderr
    assert named in lines[0], lines[0]
    assert not (tmp_path / "runs").exists()  # `fsd run` fails before it makes a run folder


@pytest.mark.parametrize("argv", [["decode", "ouster", str(PCAP), "--meta", str(META)],
                                  ["decode", "vn300", str(VECTORNAV_DATA / "F00294")]])
def test_real_captures_still_decode(argv: list[str]) -> None:
    """The control: the checks above reject bad input, not the real captures of the same verbs."""
    res = subprocess.run([PY, "-m", "services.cli.main", *argv], capture_output=True, text=True, timeout=120,
                         cwd=ROOT)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert '"summary": true' in res.stdout.splitlines()[-1]
