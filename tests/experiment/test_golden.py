"""The golden sample (tests/golden/make.py) regenerates byte for byte under every switch that changed
results before torchbc had its own arithmetic: 1 or 2 threads, MKL's code path, ATen's CPU capability."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import ROOT

GOLDEN = ROOT / "tests" / "golden"
SWITCHES = {
    "one thread": ({}, 1),
    "every switch at once": ({"MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "default"}, 2),
    "two threads": ({}, 2),
    "MKL_CBWR=COMPATIBLE": ({"MKL_CBWR": "COMPATIBLE"}, 1),
    "ATEN_CPU_CAPABILITY=default": ({"ATEN_CPU_CAPABILITY": "default"}, 2),
}
QUICK = ("one thread", "every switch at once")  # any switch that changed a result changes the second; the
# switches one by one (slow) say which


def committed() -> dict[str, bytes]:
    files = GOLDEN / "files"
    return {str(f.relative_to(files)): f.read_bytes() for f in sorted(files.rglob("*")) if f.is_file()}


@pytest.mark.parametrize("switch", [s if s in QUICK else pytest.param(s, marks=pytest.mark.slow) for s in SWITCHES])
def test_golden_sample_regenerates_byte_for_byte(switch: str, tmp_path: Path) -> None:
    env_add, threads = SWITCHES[switch]
    env = {**os.environ, **env_add}
    subprocess.run(
        [sys.executable, str(GOLDEN / "make.py"), str(tmp_path), "--threads", str(threads)], check=True, env=env
    )
    want = committed()
    got = {str(f.relative_to(tmp_path)): f.read_bytes() for f in sorted(tmp_path.rglob("*")) if f.is_file()}
    assert sorted(got) == sorted(want)
    assert len(want) >= 8 and any(k.endswith("per_task.csv") for k in want) and any("bcs" in k for k in want)
    differ = [k for k in want if got[k] != want[k]]
    assert not differ, f"{switch}: {differ} differ from the committed golden sample"
