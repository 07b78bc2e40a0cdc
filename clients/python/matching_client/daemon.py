"""Starting a matchingd daemon from Python for a camera source outside it (a simulator such as
Meta-World, or a robot driver in Python): the matcher, policy and planner roles, fed by this
process's scene frames and robot state."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Mapping

from .client import Client
from .wire import Role

EXTERNAL_SOURCE_ROLES = ("matcher", "policy", "planner")
"""The roles of a daemon whose scene frames and robot state come from a client."""


def find_matchingd(explicit: str | os.PathLike[str] | None = None) -> Path:
    """The matchingd binary: ``explicit``, else ``$MATCHINGD``, else ``matchingd`` on the PATH,
    else the workspace's ``target/{release,debug}/matchingd`` (``$CARGO_TARGET_DIR`` respected)."""
    candidates: list[Path] = []
    for value in (explicit, os.environ.get("MATCHINGD")):
        if value:
            path = Path(value)
            if not path.is_file():
                raise FileNotFoundError(f"matchingd binary {path} does not exist")
            return path
    on_path = shutil.which("matchingd")
    if on_path:
        return Path(on_path)
    repo = Path(__file__).resolve().parents[3]
    target = Path(os.environ.get("CARGO_TARGET_DIR", repo / "target"))
    candidates = [target / "release" / "matchingd", target / "debug" / "matchingd"]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(
        "no matchingd binary: build it with `cargo build --release -p matchingd`, or set MATCHINGD "
        f"(looked on the PATH and at {', '.join(map(str, candidates))})"
    )


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def config_toml(instance: str, data_dir: Path, sections: Mapping[str, Mapping[str, Any]] | None = None) -> str:
    """A daemon config with the external-source roles; ``sections`` adds keys, e.g.
    ``{"policy": {"kind": "retarget"}}`` (the daemon's default policy is the learned one built in)."""
    merged: dict[str, dict[str, Any]] = {"supervisor": {"roles": list(EXTERNAL_SOURCE_ROLES)}}
    for name, keys in (sections or {}).items():
        merged.setdefault(name, {}).update(keys)
    lines = [f"instance = {_toml_value(instance)}", f"data-dir = {_toml_value(str(data_dir))}"]
    for name, keys in merged.items():
        lines.append(f"\n[{name}]")
        lines.extend(f"{key} = {_toml_value(value)}" for key, value in keys.items())
    return "\n".join(lines) + "\n"


class Daemon:
    """A ``matchingd run`` child process on a generated config; a context manager that stops it
    (SIGTERM, then SIGKILL after ``stop_timeout_s``) and keeps its log in ``log_path``."""

    def __init__(self, instance: str | None = None, sections: Mapping[str, Mapping[str, Any]] | None = None,
                 matchingd: str | os.PathLike[str] | None = None, work_dir: str | os.PathLike[str] | None = None,
                 stop_timeout_s: float = 10.0) -> None:
        self.instance = instance or f"py-{os.getpid()}"
        self.binary = find_matchingd(matchingd)
        self._tmp = None if work_dir else tempfile.TemporaryDirectory(prefix="matchingd-")
        self.work_dir = Path(work_dir or self._tmp.name)  # type: ignore[union-attr]
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.config_path = self.work_dir / "matchingd.toml"
        self.config_path.write_text(config_toml(self.instance, self.work_dir / "data", sections))
        self.roles = list((sections or {}).get("supervisor", {}).get("roles", EXTERNAL_SOURCE_ROLES))
        """The roles the daemon runs (``supervisor.roles``)."""
        self.log_path = self.work_dir / "matchingd.log"
        self.stop_timeout_s = stop_timeout_s
        self.process: subprocess.Popen[bytes] | None = None

    def start(self, wait_s: float = 30.0) -> Client:
        """Starts the daemon and returns a client once every role it runs has sent a heartbeat."""
        log = open(self.log_path, "wb")
        self.process = subprocess.Popen([str(self.binary), "run", "--config", str(self.config_path)],
                                        stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "NO_COLOR": "1"})
        log.close()
        client = Client(self.instance)
        try:
            codes = {name: code for code, name in Role.NAMES.items()}
            client.wait_for_roles([codes[name] for name in self.roles], timeout_s=wait_s)
        except Exception:
            self.stop()
            raise RuntimeError(f"matchingd did not come up; its log:\n{self.log()}") from None
        return client

    def log(self) -> str:
        """The daemon's output so far."""
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stop(self) -> int | None:
        """Stops the daemon; returns its exit status."""
        if self.process is None:
            return None
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return self.process.returncode

    def __enter__(self) -> Client:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
        if self._tmp is not None:
            self._tmp.cleanup()
