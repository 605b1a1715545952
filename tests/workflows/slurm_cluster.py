"""A real single-node SLURM on this machine, for tests: install, start, stop.

Recipe (checked on this kind of machine, see ``shared/notes/slurm-on-one-machine.md``): Debian's
``slurm-wlm`` and ``munge``; ``munged`` runs as the munge user with the system key; ``slurmctld``
and ``slurmd`` run as root from a configuration generated in a fresh folder, with their own
ports, state, spool, pid and log files, on the loopback address. No systemd, no cgroups, no
accounting (poll ``squeue``). Every daemon this module starts is stopped by its pid file; pid
files of a run that died are remembered in a registry file so the next run stops them first.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

REGISTRY = Path(tempfile.gettempdir()) / "merg3r-slurm-test-daemons.json"
PACKAGES = ("slurm-wlm", "munge")
MUNGE_KEY = Path("/etc/munge/munge.key")
MUNGE_PID = Path("/run/munge/munged.pid")
DAEMON_NAMES = ("slurmctld", "slurmd", "munged")


class ClusterUnavailableError(Exception):
    """SLURM cannot be had here (not root, no apt, install failed): the test should skip."""


def _run(argv: list[str], timeout: float = 60, **kwargs: object) -> subprocess.CompletedProcess:
    return subprocess.run(  # type: ignore[call-overload]
        argv, capture_output=True, text=True, timeout=timeout, check=False, **kwargs
    )


def installed() -> bool:
    """Whether the SLURM daemons, client commands and munge are on PATH."""
    tools = ("slurmctld", "slurmd", "sbatch", "squeue", "sinfo", "munged", "munge", "unmunge")
    return all(shutil.which(t) or Path("/usr/sbin", t).exists() for t in tools)


def ensure_installed(timeout: float = 900) -> float:
    """Install ``slurm-wlm`` and ``munge`` from Debian when missing; returns the seconds spent.

    Raises ClusterUnavailableError when not root, without apt-get, or when the install fails.
    """
    if installed():
        return 0.0
    if os.geteuid() != 0:
        raise ClusterUnavailableError("slurm-wlm is not installed and installing it needs root")
    if shutil.which("apt-get") is None:
        raise ClusterUnavailableError("slurm-wlm is not installed and apt-get is not available")
    from tests.conftest import apt_lock

    start = time.monotonic()
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    with apt_lock():
        for argv in (["apt-get", "update"], ["apt-get", "install", "-y", *PACKAGES]):
            if installed():  # another test process installed them meanwhile
                break
            try:
                proc = _run(argv, timeout=timeout, env=env)
            except subprocess.TimeoutExpired:
                raise ClusterUnavailableError(
                    f"`{' '.join(argv)}` timed out after {timeout} s"
                ) from None
            if proc.returncode != 0:
                tail = " ".join((proc.stdout + proc.stderr).split()[-40:])
                raise ClusterUnavailableError(f"`{' '.join(argv)}` failed: {tail}")
    if not installed():
        raise ClusterUnavailableError("apt-get installed slurm-wlm and munge but a tool is missing")
    return time.monotonic() - start


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _read_pid(path: Path) -> int | None:
    try:
        return int(path.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def stop_pid(pid: int, names: tuple[str, ...] = DAEMON_NAMES, wait: float = 15) -> None:
    """SIGTERM ``pid`` if it is one of our daemons (by name), SIGKILL after ``wait`` seconds."""
    if not _alive(pid) or _comm(pid) not in names:
        return
    os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline:
        if not _alive(pid):
            return
        time.sleep(0.1)
    if _alive(pid):
        os.kill(pid, signal.SIGKILL)


def stop_leftovers() -> None:
    """Stop the daemons of an earlier run that did not shut down (by its recorded pid files)."""
    try:
        recorded = json.loads(REGISTRY.read_text())
    except (OSError, ValueError):
        return
    for entry in recorded.get("pidfiles", []):
        pid = _read_pid(Path(entry))
        if pid is not None:
            stop_pid(pid)
    for pid in recorded.get("pids", []):
        stop_pid(int(pid))
    REGISTRY.unlink(missing_ok=True)


def _munge_works() -> bool:
    try:
        cred = _run(["munge", "-n"], timeout=10)
        if cred.returncode != 0:
            return False
        check = _run(["unmunge"], timeout=10, input=cred.stdout)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return check.returncode == 0 and "Success" in check.stdout


def _prepare_munge() -> None:
    import grp
    import pwd

    uid = pwd.getpwnam("munge").pw_uid
    gid = grp.getgrnam("munge").gr_gid
    modes = {"/etc/munge": 0o700, "/run/munge": 0o755, "/var/log/munge": 0o700}
    for name, mode in {**modes, "/var/lib/munge": 0o700}.items():
        folder = Path(name)
        folder.mkdir(parents=True, exist_ok=True)
        os.chown(folder, uid, gid)
        folder.chmod(mode)
    if not MUNGE_KEY.is_file() or MUNGE_KEY.stat().st_size < 32:
        MUNGE_KEY.write_bytes(os.urandom(1024))
    os.chown(MUNGE_KEY, uid, gid)
    MUNGE_KEY.chmod(0o400)


@dataclass
class LocalSlurm:
    """A single-node cluster whose files live in ``root`` (a fresh folder per run).

    Attributes:
        root: scratch folder: ``slurm.conf``, state, spool, pid and log files.
        env: the environment for client commands and jobs (``SLURM_CONF`` points at the file).
    """

    root: Path
    env: dict[str, str] = field(default_factory=dict)
    started_munged: int | None = None
    host: str = ""

    @property
    def conf(self) -> Path:
        return self.root / "slurm.conf"

    def pidfile(self, daemon: str) -> Path:
        return self.root / f"{daemon}.pid"

    def write_conf(self) -> Path:
        """Generate the single-node configuration (unique ports, loopback address)."""
        self.host = socket.gethostname().split(".")[0]
        for sub in ("state", "spool"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        cpus = os.cpu_count() or 1
        lines = [
            "ClusterName=merg3rtest",
            f"SlurmctldHost={self.host}(127.0.0.1)",
            "SlurmUser=root",
            "SlurmdUser=root",
            f"SlurmctldPort={_free_port()}",
            f"SlurmdPort={_free_port()}",
            "AuthType=auth/munge",
            f"StateSaveLocation={self.root / 'state'}",
            f"SlurmdSpoolDir={self.root / 'spool'}",
            f"SlurmctldPidFile={self.pidfile('slurmctld')}",
            f"SlurmdPidFile={self.pidfile('slurmd')}",
            f"SlurmctldLogFile={self.root / 'slurmctld.log'}",
            f"SlurmdLogFile={self.root / 'slurmd.log'}",
            "ProctrackType=proctrack/linuxproc",
            "TaskPlugin=task/none",
            "JobAcctGatherType=jobacct_gather/none",
            "AccountingStorageType=accounting_storage/none",
            "SchedulerType=sched/builtin",
            "SelectType=select/cons_tres",
            "SelectTypeParameters=CR_Core",
            "ReturnToService=2",
            "MpiDefault=none",
            "DependencyParameters=kill_invalid_depend",
            "MinJobAge=600",
            "KillWait=5",
            f"NodeName={self.host} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory=4000 State=UNKNOWN",
            f"PartitionName=debug Nodes={self.host} Default=YES MaxTime=INFINITE State=UP",
        ]
        self.conf.write_text("\n".join(lines) + "\n")
        self.env = {**os.environ, "SLURM_CONF": str(self.conf)}
        return self.conf

    def _remember(self) -> None:
        pids = [self.started_munged] if self.started_munged else []
        REGISTRY.write_text(
            json.dumps(
                {
                    "pidfiles": [str(self.pidfile(d)) for d in ("slurmctld", "slurmd")],
                    "pids": pids,
                }
            )
        )

    def start(self, timeout: float = 60) -> None:
        """Start munged (unless one already works), slurmctld and slurmd; wait for an idle node."""
        stop_leftovers()
        self.root.mkdir(parents=True, exist_ok=True)
        self.write_conf()
        if not _munge_works():
            _prepare_munge()
            proc = _run(["su", "-s", "/bin/sh", "munge", "-c", "/usr/sbin/munged"], timeout=30)
            if proc.returncode != 0:
                raise RuntimeError(f"munged did not start: {proc.stdout}{proc.stderr}")
            self.started_munged = _read_pid(MUNGE_PID)
            self._remember()
            self._wait(_munge_works, 15, "munge -n | unmunge never succeeded")
        self._remember()
        for argv in (
            ["slurmctld", "-f", str(self.conf), "-i"],
            ["slurmd", "-f", str(self.conf)],
        ):
            proc = _run(argv, timeout=30, env=self.env)
            if proc.returncode != 0:
                raise RuntimeError(f"{argv[0]} did not start: {proc.stderr}\n{self.logs()}")
        self._wait(self._node_idle, timeout, "the node never became idle")

    def _node_idle(self) -> bool:
        proc = _run(["sinfo", "-h", "-o", "%T"], timeout=10, env=self.env)
        return proc.returncode == 0 and proc.stdout.strip() == "idle"

    def _wait(self, check: object, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if check():  # type: ignore[operator]
                return
            time.sleep(0.3)
        raise RuntimeError(f"{what} within {timeout} s\n{self.logs()}")

    def logs(self) -> str:
        """The daemons' log tails, for failure messages."""
        parts = []
        for name in ("slurmctld.log", "slurmd.log"):
            path = self.root / name
            if path.is_file():
                parts.append(f"--- {name}\n" + "\n".join(path.read_text().splitlines()[-30:]))
        return "\n".join(parts)

    def stop(self) -> None:
        """Stop slurmd, slurmctld, then the munged this run started (each by its pid)."""
        for daemon in ("slurmd", "slurmctld"):
            pid = _read_pid(self.pidfile(daemon))
            if pid is not None:
                stop_pid(pid)
        if self.started_munged:
            stop_pid(self.started_munged)
            self.started_munged = None
        REGISTRY.unlink(missing_ok=True)
