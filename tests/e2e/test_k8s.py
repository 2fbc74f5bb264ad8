"""The Kubernetes manifests of a `tern compare` sweep (sitl/k8s/): valid against the
Kubernetes 1.33 schemas (kubernetes-validate; `kubectl apply --dry-run=client` needs an API
server, which a test machine has not), consistent with each other (the shard count in
`completions` and in `--shard`, one results claim, the image docker/build.sh builds), and,
where Docker runs, flown as the cluster would: each index's pod as a container of the
project's image on a shared results folder, then the merge, whose table is the unsharded
run's."""

import os
import re
import subprocess

import kubernetes_validate
import pytest
import yaml

from conftest import BIN, ROOT

K8S = ROOT / "sitl" / "k8s"
K8S_VERSION = "1.33"


def manifests():
    return {p.name: list(yaml.safe_load_all(p.read_text())) for p in sorted(K8S.glob("*.yaml"))}


def container(doc):
    return doc["spec"]["template"]["spec"]["containers"][0]


def test_every_manifest_is_valid_for_kubernetes():
    found = manifests()
    assert set(found) == {"compare-job.yaml", "merge-job.yaml", "results-pvc.yaml"}
    for name, docs in found.items():
        for doc in docs:
            kubernetes_validate.validate(doc, K8S_VERSION, strict=True)
    # The validator does refuse a wrong field.
    bad = found["merge-job.yaml"][0]
    bad["spec"]["completionz"] = 3
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, K8S_VERSION, strict=True)


def test_the_manifests_agree_with_each_other_and_with_the_image():
    m = manifests()
    job = m["compare-job.yaml"][0]
    merge = m["merge-job.yaml"][0]
    pvc = m["results-pvc.yaml"][0]
    assert job["spec"]["completionMode"] == "Indexed"
    args = container(job)["args"]
    shard = args[args.index("--shard") + 1]
    assert shard == f"$(SHARD)/{job['spec']['completions']}"
    env = {e["name"]: e for e in container(job)["env"]}
    assert "job-completion-index" in env["SHARD"]["valueFrom"]["fieldRef"]["fieldPath"]
    assert args[args.index("--out") + 1].startswith("/results/shard-$(SHARD)")
    for doc in (job, merge):
        claims = [v["persistentVolumeClaim"]["claimName"] for v in doc["spec"]["template"]["spec"]["volumes"]]
        assert claims == [pvc["metadata"]["name"]]
        assert container(doc)["volumeMounts"][0]["mountPath"] == "/results"
    build = (ROOT / "docker" / "build.sh").read_text()
    for doc in (job, merge):
        assert f"-t {container(doc)['image']}" in build
    for i, a in enumerate(args):
        if a == "--scenario":
            local = ROOT / "sitl" / "scenarios" / args[i + 1].removeprefix("/scenarios/")
            assert local.exists(), f"{args[i + 1]} is not in the image"


def expand(args, index):
    """What Kubernetes does to $(SHARD) in a container's arguments."""
    return [a.replace("$(SHARD)", str(index)) for a in args]


@pytest.mark.skipif(not os.environ.get("TERN_DOCKER_TESTS"), reason="set TERN_DOCKER_TESTS=1 (needs docker/build.sh's images)")
def test_the_sweep_runs_as_the_cluster_would_run_it(tmp_path):
    m = manifests()
    job = m["compare-job.yaml"][0]
    args = list(container(job)["args"])
    # Two seeds instead of the manifest's: the same pods, a smaller sweep.
    args[args.index("--seeds") + 1] = "2"
    results = tmp_path / "results"
    results.mkdir()
    image = container(job)["image"]
    for k in range(job["spec"]["completions"]):
        subprocess.run(["docker", "run", "--rm", "--name", f"terne2e-k8s-{k}", "-v", f"{results}:/results",
                        image, *expand(args, k)], check=True, capture_output=True, timeout=300)
    merge_args = container(m["merge-job.yaml"][0])["args"]
    subprocess.run(["docker", "run", "--rm", "--name", "terne2e-k8s-merge", "-v", f"{results}:/results",
                    image, *merge_args], check=True, capture_output=True, timeout=120)
    # The unsharded sweep, here: the same table.
    local = [re.sub(r"^/scenarios/", str(ROOT / "sitl" / "scenarios") + "/", a)
             for a in args[:args.index("--shard")]]
    unsharded = subprocess.run([str(BIN / "tern"), *local, "--quiet"], check=True,
                               capture_output=True).stdout
    assert (results / "table.md").read_bytes() == unsharded
    assert (results / "table.csv").exists()
