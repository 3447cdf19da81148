"""`--ray` input checks that need no cluster (and run without Ray installed)."""

from __future__ import annotations

import os

import pytest
from cli_helpers import one_line_error, run_here, run_script
from ray_cluster import without_modules


def test_ray_flag_without_ray_installed_says_how_to_install(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(without_modules(tmp_path / "hide", "ray"))}
    for script, args in (
        ("evaluate.py", ["--target", "simple", "--methods", "fitness", "--tasks", "2"]),
        ("train.py", ["--source", "simple", "--runs", "2"]),
    ):
        r = run_script(script, *args, "--ray", "auto", "--out", str(tmp_path / script), cwd=tmp_path, env=env)
        one_line_error(r, "--ray needs Ray", "pip install 'torchbc[ray]'")
        assert not (tmp_path / script).exists()


@pytest.mark.parametrize("address", ["nonsense", "host:port", "127.0.0.1:0", "127.0.0.1:99999", "ray://", "a b:1"])
def test_malformed_ray_address(tmp_path, address, capsys):
    from torchbc.cli.evaluate import main

    r = run_here(
        main,
        "--target",
        "simple",
        "--tasks",
        "2",
        "--ray",
        address,
        "--out",
        str(tmp_path / "o"),
        cwd=tmp_path,
        capsys=capsys,
    )
    one_line_error(r, repr(address), "allowed:")
    assert not (tmp_path / "o").exists()
