"""`flows fit -m` sweeps (local runs, the SLURM job array it would submit), `flows compare`, `--print-config`
and the provenance in config.yaml."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
from importlib import metadata
from pathlib import Path

import pytest
import yaml
from fit_utils import DEMO_CONFIG, REPO_ROOT, flows_cli, logged_series, make_data_root, tiny_overrides

from flows.cli import main
from flows.config import ConfigError
from flows.config.sweep import parse_grid, split_values

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_grid_axes_order_and_brackets():
    grid = parse_grid(["a=1", "optim.lr=1e-3,1e-4", "finetune.freeze=[encoder,prior]", "trainer=cpu,default"])
    assert grid.fixed == ["a=1", "finetune.freeze=[encoder,prior]"]
    assert grid.axes == [("optim.lr", ["1e-3", "1e-4"]), ("trainer", ["cpu", "default"])]
    runs = grid.runs()
    assert len(runs) == 4 and runs[1] == ["a=1", "finetune.freeze=[encoder,prior]", "optim.lr=1e-3", "trainer=default"]
    assert [v["optim.lr"] for v in grid.values()] == ["1e-3", "1e-3", "1e-4", "1e-4"]  # first axis slowest
    assert split_values("[a],[b,c],'x,y'") == ["[a]", "[b,c]", "'x,y'"]


@pytest.mark.parametrize("overrides, message", [
    (["run.dir=a,b"], "run.dir cannot be swept"), (["x=1", "x=2"], "given twice"), (["x=[1,2"], "unbalanced"),
    (["x=1,,2"], "empty value"),
])
def test_grid_refusals(overrides, message):
    with pytest.raises(ConfigError, match=message):
        parse_grid(overrides)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """A local two-run sweep over optim.lr (2 optimizer steps each, one validation)."""
    tmp = tmp_path_factory.mktemp("sweep")
    data = make_data_root(tmp / "data", num_train=4, num_val=2)
    sweep_dir = tmp / "sweep"
    proc = flows_cli("fit", "-m", "--config", str(DEMO_CONFIG), *tiny_overrides(data, sweep_dir),
                     "trainer.max_epochs=1", "optim.lr=1e-3,1e-2")
    return {"dir": sweep_dir, "data": data, "out": proc.stdout}


def test_local_sweep_layout(sweep):
    record = json.loads((sweep["dir"] / "sweep.json").read_text())
    assert record["launcher"] == "local" and record["axes"] == {"optim.lr": ["1e-3", "1e-2"]}
    assert [r["name"] for r in record["runs"]] == ["0", "1"]
    for run, lr, text in zip(record["runs"], (1e-3, 1e-2), ("1e-3", "1e-2"), strict=True):
        assert run["status"] == "done" and run["exit_code"] == 0 and run["values"] == {"optim.lr": text}
        assert f"optim.lr={text}" in run["overrides"] and run["best"]["monitor"] == "val/mAP"
        assert Path(run["dir"]) == sweep["dir"] / run["name"] and f"run.dir={run['dir']}" in run["overrides"]
        stored = yaml.safe_load((Path(run["dir"]) / "config.yaml").read_text())
        assert stored["optim"]["lr"] == pytest.approx(lr) and stored["run"]["dir"] == run["dir"]
        assert stored["provenance"]["overrides"] == run["overrides"]
        assert (Path(run["dir"]) / "checkpoints" / "best.ckpt").is_file()


def test_config_records_provenance(sweep):
    stored = yaml.safe_load((sweep["dir"] / "0" / "config.yaml").read_text())["provenance"]
    head = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:
        assert stored["git_commit"] == head.stdout.strip() and isinstance(stored["git_dirty"], bool)
    else:
        assert stored["git_commit"] is None
    assert stored["versions"] == {p: metadata.version(p) for p in ("torch", "lightning", "torchmetrics", "numpy")}
    assert stored["config_file"] == str(DEMO_CONFIG)


def test_compare_a_sweep(sweep, tmp_path):
    assert main(["compare", str(sweep["dir"]), "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "compare.json").read_text())
    assert [r["dir"] for r in report["runs"]] == [str(sweep["dir"] / "0"), str(sweep["dir"] / "1")]
    assert report["runs"][0]["config_diff"] == {}
    assert report["runs"][1]["config_diff"] == {"optim.lr": {"first": 0.001, "this": 0.01}}
    for r in report["runs"]:
        run_dir = Path(r["dir"])
        val = logged_series(run_dir, "val/mAP")  # independently read from the CSV
        assert r["steps"] == 2 and r["wall_s"] > 0  # 4 scenes / batch 2 = 2 optimizer steps
        assert r["best"]["value"] == pytest.approx(max(val.values())) and r["best"]["step"] == 2
        assert r["best"]["metrics"]["val/minADE"] == pytest.approx(logged_series(run_dir, "val/minADE")[1])
    md = (tmp_path / "compare.md").read_text()
    assert "`optim.lr`: 0.001 -> 0.01" in md and md.count("\n| ") == 3  # header + 2 runs
    assert (tmp_path / "curves.png").read_bytes()[:8] == PNG_MAGIC


def test_compare_refuses_a_non_run(tmp_path, capsys):
    assert main(["compare", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert "not a run directory (no config.yaml)" in capsys.readouterr().err


def test_print_config_fit_and_sweep(sweep, tmp_path, capsys):
    run_dir = tmp_path / "never"
    assert main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(sweep["data"], run_dir), "optim.lr=0.5",
                 "--print-config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["optim"]["lr"] == 0.5 and printed["run"]["dir"] == str(run_dir) and not run_dir.exists()
    assert "optim.lr=0.5" in printed["provenance"]["overrides"]
    assert main(["fit", "-m", "--config", str(DEMO_CONFIG), *tiny_overrides(sweep["data"], run_dir), "seed=1,2,3",
                 "--print-config"]) == 0
    docs = capsys.readouterr().out.split("# sweep run ")[1:]
    assert [yaml.safe_load(d.split("\n", 1)[1])["seed"] for d in docs] == [1, 2, 3] and not run_dir.exists()


def test_print_config_finetune(sweep, capsys):
    src = sweep["dir"] / "0" / "export" / "flows.ckpt"
    assert main(["finetune", "--from", str(src), "optim.lr=0.25", "--print-config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["optim"]["lr"] == 0.25 and printed["finetune"]["source"] == str(src)
    assert printed["provenance"]["overrides"] == ["optim.lr=0.25"]


def _fake_slurm(bin_dir: Path, capture: Path) -> dict[str, str]:
    """srun (submitit only looks for it) and an sbatch that keeps the script it is given and answers a job id."""
    bin_dir.mkdir()
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 0\n")
    (bin_dir / "sbatch").write_text(f'#!/bin/sh\ncp "$1" {capture}\necho "Submitted batch job 4242"\n')
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    return {"PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}


def test_slurm_sweep_job_description(sweep, tmp_path, monkeypatch):
    capture = tmp_path / "submitted.sh"
    monkeypatch.setenv("PATH", _fake_slurm(tmp_path / "bin", capture)["PATH"])
    sweep_dir = tmp_path / "array"
    rc = main(["fit", "-m", "--launcher", "slurm", "--slurm", "partition=gpu", "--slurm", "time=240",
               "--slurm", "gpus_per_node=1", "--slurm", "array_parallelism=2", "--config", str(DEMO_CONFIG),
               *tiny_overrides(sweep["data"], sweep_dir), "optim.lr=1e-3,1e-4", "seed=0,1"])
    assert rc == 0
    script = capture.read_text()
    for line in ("#SBATCH --array=0-3%2", "#SBATCH --partition=gpu", "#SBATCH --time=240", "#SBATCH --gpus-per-node=1",
                 "#SBATCH --job-name=flows-array"):
        assert line in script, line
    assert "-m submitit.core._submit" in script and str(sweep_dir / "slurm") in script
    record = json.loads((sweep_dir / "sweep.json").read_text())
    assert record["launcher"] == "slurm" and [r["job_id"] for r in record["runs"]] == [f"4242_{i}" for i in range(4)]
    for i, run in enumerate(record["runs"]):
        # what task i will run: the pickled call submitit's job unpickles
        with open(sweep_dir / "slurm" / f"4242_{i}" / f"4242_{i}_submitted.pkl", "rb") as f:
            delayed = pickle.load(f)
        assert delayed.function.__name__ == "fit_job"
        argv = delayed.args[0]
        assert argv[:2] == ["--config", str(DEMO_CONFIG)] and argv[-1] == f"run.dir={sweep_dir / str(i)}"
        assert [a for a in argv if a.startswith(("optim.lr=", "seed="))] == [f"optim.lr={run['values']['optim.lr']}",
                                                                          f"seed={run['values']['seed']}"]
    assert [(r["values"]["optim.lr"], r["values"]["seed"]) for r in record["runs"]] == [
        ("1e-3", "0"), ("1e-3", "1"), ("1e-4", "0"), ("1e-4", "1")]


def test_slurm_unknown_parameter(sweep, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PATH", _fake_slurm(tmp_path / "bin", tmp_path / "x.sh")["PATH"])
    rc = main(["fit", "-m", "--launcher", "slurm", "--slurm", "partishun=gpu", "--config", str(DEMO_CONFIG),
               *tiny_overrides(sweep["data"], tmp_path / "s"), "seed=0,1"])
    assert rc == 2 and "partishun" in capsys.readouterr().err and not (tmp_path / "x.sh").exists()


def test_sweep_checks_every_run_first(sweep, tmp_path, capsys):
    rc = main(["fit", "-m", "--config", str(DEMO_CONFIG), *tiny_overrides(sweep["data"], tmp_path / "s"),
               "trainer=cpu,nosuch"])
    assert rc == 2 and "sweep run 1 (trainer=nosuch)" in capsys.readouterr().err and not (tmp_path / "s").exists()
