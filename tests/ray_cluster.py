"""A real Ray cluster on this machine, bound to loopback, for the --ray tests.

`ray start --head` in a private temp folder, with a fresh auth token, every
address 127.0.0.1 (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 is Ray's own switch for a
single-machine cluster). `stop()` kills exactly this cluster's processes (found
by a marker in their environment), so nothing else on the machine is touched.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BLOCKER = '''
import sys


class _Missing:
    """Makes {names} unimportable, as on a machine where they are not installed."""

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {names!r}:
            raise ModuleNotFoundError("No module named " + repr(name), name=name)
        return None


sys.meta_path.insert(0, _Missing())
'''


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def without_modules(folder: Path, *names: str) -> Path:
    """A folder whose sitecustomize.py hides `names` from any Python started with it on PYTHONPATH."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sitecustomize.py").write_text(BLOCKER.format(names=set(names)))
    return folder


class LoopbackCluster:
    def __init__(self, cpus: int = 2, hide: tuple[str, ...] = ()) -> None:
        self.root = Path(tempfile.mkdtemp(prefix="tbcray", dir="/tmp"))  # short: Ray's socket paths are limited
        token = self.root / "token"
        token.write_text(secrets.token_hex(32))
        self.marker = f"TORCHBC_TEST_CLUSTER={self.root.name}"
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        # what a driver needs to talk to this cluster
        self.env = {
            **os.environ,
            "RAY_AUTH_TOKEN_PATH": str(token),
            "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
            "RAY_USAGE_STATS_ENABLED": "0",
            "PYTHONUNBUFFERED": "1",
        }
        start_env = {**self.env, "TORCHBC_TEST_CLUSTER": self.root.name}
        if hide:
            start_env["PYTHONPATH"] = str(without_modules(self.root / "hide", *hide))
        ray = shutil.which("ray") or str(Path(sys.executable).with_name("ray"))
        r = subprocess.run(
            [
                ray,
                "start",
                "--head",
                "--node-ip-address=127.0.0.1",
                f"--port={self.port}",
                f"--num-cpus={cpus}",
                "--num-gpus=0",
                "--include-dashboard=false",
                "--disable-usage-stats",
                f"--temp-dir={self.root / 'ray'}",
            ],
            env=start_env,
            capture_output=True,
            text=True,
            timeout=180,
        )
        if r.returncode != 0:
            self.stop()
            raise RuntimeError(f"ray start failed:\n{r.stdout}\n{r.stderr}")
        # `--ray auto` reads RAY_ADDRESS before the machine's latest cluster: with test workers running
        # clusters side by side (pytest -n 2), the latest may be the other worker's, with another token
        self.env["RAY_ADDRESS"] = self.address

    def pids(self) -> list[int]:
        out = []
        for p in Path("/proc").iterdir():
            if p.name.isdigit():
                try:
                    if self.marker.encode() in (p / "environ").read_bytes().split(b"\0"):
                        out.append(int(p.name))
                except OSError:
                    pass
        return out

    def shard_workers(self) -> list[int]:
        """Workers of this cluster running a torchbc shard right now (Ray titles a busy worker ray::<task>)."""
        out = []
        for pid in self.pids():
            try:
                if Path(f"/proc/{pid}/cmdline").read_bytes().startswith(b"ray::_ray_shard"):
                    out.append(pid)
            except OSError:
                pass
        return out

    def stop(self) -> None:
        for _ in range(3):
            pids = self.pids()
            if not pids:
                break
            for pid in pids:
                try:
                    os.kill(pid, signal.SIGKILL)
                except OSError:
                    pass
            time.sleep(0.5)
        shutil.rmtree(self.root, ignore_errors=True)
