"""`tern compare` as a Slurm array on a real single-node cluster the test starts itself
(slurm_cluster.py): sitl/slurm/submit.sh flies an 8-task array and merges it once every task
succeeded; the merged table is byte for byte the unsharded run's. A task cancelled
(`scancel` of one index) leaves a merge that names the missing shard and its flights;
rerunning that index completes it."""

import subprocess

import pytest

from conftest import BIN, ROOT
from slurm_cluster import Cluster, available

SLURM = ROOT / "sitl" / "slurm"
SCENARIOS = ROOT / "sitl" / "scenarios"
# 2 scenarios x 3 observers x 2 noise families x 8 seeds, 10 Hz: 96 flights.
MATRIX = ["--scenario", str(SCENARIOS / "paper-1.toml"), "--scenario", str(SCENARIOS / "paper-2.toml"),
          "--estimators", "pf,ekf,ekf_gated", "--noise", "gaussian,outliers", "--seeds", "8",
          "--sensor-hz", "10"]
SHARDS = 8

why_not = available()
pytestmark = pytest.mark.skipif(why_not is not None, reason=why_not or "")


@pytest.fixture(scope="module")
def cluster():
    c = Cluster()
    try:
        yield c
    finally:
        c.close()


@pytest.fixture(scope="module")
def unsharded(tmp_path_factory):
    """The same matrix flown in one `tern compare`: its Markdown table."""
    md = tmp_path_factory.mktemp("unsharded") / "table.md"
    subprocess.run([str(BIN / "tern"), "compare", *MATRIX, "--md", str(md), "--quiet"],
                   check=True, stdout=subprocess.DEVNULL)
    return md.read_bytes()


def submit(cluster, out):
    env = dict(cluster.env, TERN=str(BIN / "tern"))
    r = subprocess.run([str(SLURM / "submit.sh"), str(SHARDS), str(out), *MATRIX],
                       env=env, capture_output=True, text=True, check=True)
    words = r.stdout.split()
    assert words[0] == "array" and words[2] == "merge", r.stdout
    return words[1], words[3]


def test_an_array_and_its_merge_give_the_unsharded_table(cluster, unsharded, tmp_path):
    out = tmp_path / "sweep"
    array, merge = submit(cluster, out)
    cluster.wait_jobs([array, merge], timeout=180)
    table = out / "table.md"
    assert table.exists(), f"no merged table: {cluster.logs()}"
    assert table.read_bytes() == unsharded
    assert (out / "table.csv").exists()
    assert sorted(p.name for p in out.glob("shard-*.json")) == sorted(
        f"shard-{k}.json" for k in range(SHARDS))


def test_a_cancelled_task_is_named_by_the_merge_and_its_rerun_completes_it(cluster, unsharded, tmp_path):
    out = tmp_path / "sweep"
    array, merge = submit(cluster, out)
    cluster.run("scancel", f"{array}_3")
    cluster.wait_jobs([array], timeout=180)
    # The merge waits for every task to succeed: it never runs now.
    cluster.run("scancel", merge)
    env = dict(cluster.env, TERN=str(BIN / "tern"))
    r = subprocess.run(["bash", str(SLURM / "merge.sbatch"), str(out)], env=env,
                       capture_output=True, text=True)
    assert r.returncode != 0
    assert "shard 3/8 absent" in r.stderr, r.stderr
    assert "12 of 96 flights missing (flights 3, 11, 19, 27, 35, ...)" in r.stderr, r.stderr
    assert not (out / "table.md").exists()
    # Rerun only that index, then merge again.
    rerun = subprocess.run(["sbatch", "--parsable", f"--chdir={out}", "--array=3",
                            str(SLURM / "compare.sbatch"), str(SHARDS), str(out), *MATRIX],
                           env=env, capture_output=True, text=True, check=True).stdout.strip()
    cluster.wait_jobs([rerun], timeout=120)
    r = subprocess.run(["bash", str(SLURM / "merge.sbatch"), str(out)], env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (out / "table.md").read_bytes() == unsharded
