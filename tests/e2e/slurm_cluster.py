"""A real single-node Slurm cluster for the tests, started and stopped by them: munged with a
fresh key, slurmctld and slurmd with a generated slurm.conf for this host's cores and memory,
all in one temporary folder, on free ports; nothing left behind. Needs root (as CI and the
README's test command run) and Debian's slurmctld, slurmd, slurm-client and munge, which
tests/run installs."""

import os
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

DAEMONS = ("munged", "mungekey", "slurmctld", "slurmd", "sbatch", "squeue", "scancel", "sinfo")


def available():
    """Why a cluster cannot be started here, or None if it can."""
    missing = [d for d in DAEMONS if shutil.which(d) is None]
    if missing:
        return f"not installed: {', '.join(missing)} (tests/run installs them)"
    if os.geteuid() != 0:
        return "slurmd needs root here"
    return None


def _free_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _mem_mb():
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemTotal:"):
            return int(line.split()[1]) // 1024
    return 1024


class Cluster:
    """munged, slurmctld and slurmd for one node (this host), in `self.dir`. `env` is the
    environment a client needs (SLURM_CONF)."""

    def __init__(self):
        self.dir = Path(tempfile.mkdtemp(prefix="tern-slurm-"))
        self.procs = []
        d = self.dir
        for sub in ("state", "spool", "log"):
            (d / sub).mkdir()
        host = socket.gethostname().split(".")[0]
        self.socket = d / "munge.sock"
        subprocess.run(["mungekey", "--create", f"--keyfile={d / 'munge.key'}"], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        conf = d / "slurm.conf"
        conf.write_text("\n".join([
            "ClusterName=terntest",
            f"SlurmctldHost={host}(127.0.0.1)",
            "SlurmUser=root",
            "SlurmdUser=root",
            f"SlurmctldPort={_free_port()}",
            f"SlurmdPort={_free_port()}",
            "AuthType=auth/munge",
            "CredType=cred/munge",
            f"AuthInfo=socket={self.socket}",
            f"StateSaveLocation={d / 'state'}",
            f"SlurmdSpoolDir={d / 'spool'}",
            f"SlurmctldPidFile={d / 'slurmctld.pid'}",
            f"SlurmdPidFile={d / 'slurmd.pid'}",
            f"SlurmctldLogFile={d / 'log' / 'slurmctld.log'}",
            f"SlurmdLogFile={d / 'log' / 'slurmd.log'}",
            # No cgroups in a container: track jobs by process group, no task plugin.
            "ProctrackType=proctrack/pgid",
            "TaskPlugin=task/none",
            "SelectType=select/cons_tres",
            "SelectTypeParameters=CR_CPU",
            "JobAcctGatherType=jobacct_gather/none",
            "AccountingStorageType=accounting_storage/none",
            "MpiDefault=none",
            "ReturnToService=2",
            "SchedulerType=sched/backfill",
            # Schedule and clean up at once: a test's jobs are seconds long.
            "SchedulerParameters=sched_interval=1",
            "MinJobAge=300",
            f"NodeName={host} NodeAddr=127.0.0.1 CPUs={os.cpu_count()} "
            f"RealMemory={max(512, _mem_mb() // 2)} State=UNKNOWN",
            "PartitionName=tern Nodes=ALL Default=YES MaxTime=INFINITE State=UP",
            "",
        ]))
        self.env = dict(os.environ, SLURM_CONF=str(conf))
        try:
            self._start(["munged", "-F", "--force", f"--socket={self.socket}",
                         f"--key-file={d / 'munge.key'}", f"--pid-file={d / 'munged.pid'}",
                         f"--seed-file={d / 'munged.seed'}", f"--log-file={d / 'log' / 'munged.log'}"])
            self._wait(lambda: self.socket.exists(), "munged's socket")
            self._start(["slurmctld", "-D", "-f", str(conf)])
            self._start(["slurmd", "-D", "-f", str(conf)])
            self._wait(self._node_idle, "the node idle in sinfo", timeout=30)
        except BaseException:
            self.close()
            raise

    def _start(self, args):
        log = open(self.dir / "log" / (Path(args[0]).name + ".out"), "wb")
        self.procs.append(subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT,
                                           env=self.env, start_new_session=True))

    def _wait(self, cond, what, timeout=10):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for p in self.procs:
                if p.poll() is not None:
                    raise RuntimeError(f"{p.args[0]} exited {p.returncode}: {self.logs()}")
            if cond():
                return
            time.sleep(0.2)  # polling a daemon's readiness, bounded
        raise TimeoutError(f"no {what} within {timeout} s: {self.logs()}")

    def _node_idle(self):
        r = subprocess.run(["sinfo", "-h", "-o", "%T"], env=self.env, capture_output=True, text=True)
        return r.returncode == 0 and r.stdout.strip() == "idle"

    def run(self, *args, check=True):
        """A Slurm client command against this cluster."""
        return subprocess.run(list(args), env=self.env, capture_output=True, text=True, check=check)

    def wait_jobs(self, job_ids, timeout):
        """Waits until none of `job_ids` is pending or running."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            r = self.run("squeue", "-h", "-j", ",".join(job_ids), "-o", "%i %T", check=False)
            if r.returncode == 0 and not r.stdout.strip():
                return
            time.sleep(0.5)  # polling the queue, bounded
        raise TimeoutError(f"jobs {job_ids} still queued after {timeout} s: {self.logs()}")

    def logs(self):
        out = []
        for f in sorted((self.dir / "log").glob("*")):
            out.append(f"--- {f.name}\n" + f.read_text(errors="replace")[-2000:])
        return "\n".join(out)

    def close(self):
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
        for p in reversed(self.procs):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        shutil.rmtree(self.dir, ignore_errors=True)
