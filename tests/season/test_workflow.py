"""The Snakemake workflow parses and plans the sample season; the generic-cluster submit and
status scripts submit, report and fail for real. (The end-to-end run is `make season`.)"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PROFILE = ROOT / "workflow" / "profiles" / "cluster-generic"
SNAKEMAKE = Path(sys.executable).with_name("snakemake")


@pytest.mark.skipif(not SNAKEMAKE.exists(), reason="the [workflow] extra is not installed")
def test_the_workflow_plans_every_visit_of_the_sample(tmp_path: Path) -> None:
    for v in ("v0", "v1"):  # bags need only exist for the plan
        for name in ("survey.bag", "phenotyping.bag"):
            (tmp_path / "data" / v).mkdir(parents=True, exist_ok=True)
            (tmp_path / "data" / v / name).write_bytes(b"")
    cfg = tmp_path / "season.yaml"
    cfg.write_text(
        f"work: {tmp_path}/work\nsite: recipes/greenhouse.toml\nvisits:\n"
        + "".join(f"  - {{name: {v}, date: '2026-05-{d}', survey: {tmp_path}/data/{v}/survey.bag, "
                  f"phenotyping: {tmp_path}/data/{v}/phenotyping.bag}}\n" for v, d in (("v1", "11"), ("v0", "04"))))
    r = subprocess.run([str(SNAKEMAKE), "-s", "workflow/Snakefile", "--configfile", str(cfg), "-n", "--cores", "1",
                        "--quiet", "rules"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr + r.stdout
    counts = {line.split()[0]: int(line.split()[1]) for line in r.stdout.splitlines()
              if len(line.split()) == 2 and line.split()[1].isdigit()}
    assert counts["map"] == counts["detect"] == counts["frames"] == counts["traverse"] == 2
    assert counts["plan"] == 1  # the route is planned on the first visit's map, as make demo does
    assert "eval_detect" not in counts  # no truth given


def _wait(spool: Path, job: str, env: dict[str, str]) -> str:
    for _ in range(100):
        st = subprocess.run([str(PROFILE / "status.sh"), job], capture_output=True, text=True, env=env,
                            check=True).stdout.strip()
        if st != "running":
            return st
        time.sleep(0.1)
    return "running"


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_submit_and_status_scripts_run_jobs_and_report_their_end(tmp_path: Path) -> None:
    env = {**os.environ, "PHENO_CLUSTER_SPOOL": str(tmp_path / "spool")}
    ok, bad = tmp_path / "ok.sh", tmp_path / "bad.sh"
    ok.write_text(f"echo hello > {tmp_path}/out.txt\n")
    bad.write_text("exit 3\n")
    jobs = {}
    for script in (ok, bad):
        r = subprocess.run([str(PROFILE / "submit.sh"), "1", str(script)], capture_output=True, text=True, env=env,
                           check=True)
        jobs[script.name] = r.stdout.strip()
        assert jobs[script.name].startswith("job")
    assert _wait(tmp_path / "spool", jobs["ok.sh"], env) == "success"
    assert (tmp_path / "out.txt").read_text() == "hello\n"
    assert _wait(tmp_path / "spool", jobs["bad.sh"], env) == "failed"
    st = subprocess.run([str(PROFILE / "status.sh"), "job-never-submitted"], capture_output=True, text=True, env=env)
    assert st.stdout.strip() == "failed"


@pytest.mark.skipif(shutil.which("setsid") is None, reason="needs setsid")
def test_cancel_stops_a_jobs_whole_process_group(tmp_path: Path) -> None:
    env = {**os.environ, "PHENO_CLUSTER_SPOOL": str(tmp_path / "spool")}
    job = tmp_path / "long.sh"
    job.write_text(f"sleep 30 & echo $! > {tmp_path}/child.pid; wait\n")
    jid = subprocess.run([str(PROFILE / "submit.sh"), "1", str(job)], capture_output=True, text=True, env=env,
                         check=True).stdout.strip()
    for _ in range(50):
        if (tmp_path / "child.pid").exists() and (tmp_path / "child.pid").read_text().strip():
            break
        time.sleep(0.1)
    child = int((tmp_path / "child.pid").read_text())
    assert _wait(tmp_path / "spool", jid, env) == "running"
    subprocess.run([str(PROFILE / "cancel.sh"), jid], env=env, check=True)
    assert _wait(tmp_path / "spool", jid, env) == "failed"
    time.sleep(0.2)
    assert not Path(f"/proc/{child}").exists() or "zombie" in Path(f"/proc/{child}/status").read_text().lower()
