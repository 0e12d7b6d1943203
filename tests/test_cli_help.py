"""Every help text, and every command line the README shows (issue 14 items 1 and 9).

`--help` of every (sub)command and an override error must come without importing torch or Lightning; every
subcommand has a description and every option a help text; each `flows ...` line of the README parses with the
real parser, and runs on tiny data where that is feasible on a CPU (the paper's 4-GPU recipes only parse).
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from fit_utils import DEMO_CONFIG, REPO_ROOT, TINY_MODEL, TINY_RUN, make_data_root, tiny_overrides

from flows.cli import build_parser, main

README = REPO_ROOT / "README.md"
NESTED = {"oracle", "dump", "merge"}  # sub-subcommands


def _parsers(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(command path, parser, help line) of every subcommand, depth first."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield (*path, name), sub, helps.get(name)
                yield from _parsers(sub, (*path, name))


PROBE = """
import contextlib, io, json, sys
from flows.cli import build_parser, main
import argparse

def walk(parser, path=()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*path, name)
                yield from walk(sub, (*path, name))

paths = list(walk(build_parser()))
codes = []
for path in [(), *paths]:
    with contextlib.redirect_stdout(io.StringIO()):
        try:
            main([*path, "--help"])
        except SystemExit as e:
            codes.append(e.code)
with contextlib.redirect_stderr(io.StringIO()) as err:
    rc = main(["fit", "--config", "configs/demo.yaml", "trainer.max_stepz=4"])
with contextlib.redirect_stderr(io.StringIO()) as sweep_err:
    sweep_rc = main(["fit", "-m", "--config", "configs/demo.yaml", "optim.lr=1e-3,1e-4", "trainer.max_stepz=4"])
with contextlib.redirect_stderr(io.StringIO()) as value_err:
    value_rc = main(["fit", "-m", "--config", "configs/demo.yaml", "trainer.max_steps=4,four"])
with contextlib.redirect_stdout(io.StringIO()) as printed:
    print_rc = main(["fit", "--config", "configs/demo.yaml", "trainer.max_steps=7", "--print-config"])
with contextlib.redirect_stdout(io.StringIO()) as sweep_printed:
    sweep_print_rc = main(["fit", "-m", "--config", "configs/demo.yaml", "seed=3,4", "--print-config"])
with contextlib.redirect_stderr(io.StringIO()) as report_err:
    report_rc = main(["report", "--ckpt", "no-such.ckpt", "--data", "no-such-dir", "--out", "unused"])
print(json.dumps({"helps": len(codes), "codes": sorted(set(codes)), "rc": rc, "err": err.getvalue(),
                  "sweep_rc": sweep_rc, "sweep_err": sweep_err.getvalue(), "value_rc": value_rc,
                  "value_err": value_err.getvalue(),
                  "print_rc": print_rc, "printed": printed.getvalue(),
                  "sweep_print_rc": sweep_print_rc, "sweep_printed": sweep_printed.getvalue(),
                  "report_rc": report_rc, "report_err": report_err.getvalue(),
                  "heavy": [m for m in ("torch", "lightning") if m in sys.modules]}))
"""


def test_help_and_override_errors_need_no_torch():
    proc = subprocess.run([sys.executable, "-c", PROBE], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["heavy"] == [], out
    assert out["codes"] == [0] and out["helps"] == 1 + len(list(_parsers(build_parser())))
    assert out["rc"] == 2 and "trainer.max_stepz" in out["err"] and "did you mean 'max_steps'" in out["err"]
    # issue 15's commands keep the rule: a sweep's bad override, --print-config (of a run and of a sweep's runs)
    # and report's missing inputs
    assert out["sweep_rc"] == 2 and "trainer.max_stepz" in out["sweep_err"]
    assert out["value_rc"] == 2 and "sweep run 1 (trainer.max_steps=four)" in out["value_err"], out["value_err"]
    assert out["print_rc"] == 0 and "max_steps: 7" in out["printed"] and "provenance:" in out["printed"]
    assert out["sweep_print_rc"] == 0 and out["sweep_printed"].count("# sweep run ") == 2
    assert [line for line in out["sweep_printed"].splitlines() if line.startswith("seed:")] == ["seed: 3", "seed: 4"]
    assert out["report_rc"] == 2 and "--ckpt no-such.ckpt" in out["report_err"]


def test_every_command_and_option_is_described():
    parser = build_parser()
    missing = []
    for path, sub, help_line in _parsers(parser):
        name = " ".join(path)
        if not help_line:
            missing.append(f"flows {name}: no help line in its parent's list")
        if len(path) == 1 and not sub.description:
            missing.append(f"flows {name}: no description")
        for action in sub._actions:
            if isinstance(action, argparse._SubParsersAction | argparse._HelpAction):
                continue
            if not action.help:
                missing.append(f"flows {name} {'/'.join(action.option_strings) or action.dest}: no help")
        sub.format_help()  # every help renders (a bad % in a help string would raise here)
    assert not missing, "\n".join(missing)


# --------------------------------------------------------------------------- README command lines


def readme_commands() -> list[str]:
    """The `flows ...` lines of the README: the first cell of each Commands-table row and every indented code line."""
    text = README.read_text()
    lines = []
    for line in text.splitlines():
        table = re.match(r"\| `(flows [^`]+)`", line)
        if table:
            lines.append(table.group(1).replace("\\|", "|"))
        elif line.startswith("    flows "):
            lines.append(line.strip().split("  #")[0].strip())
    return lines


def _unbracket(token: str) -> str:
    """A token without the README's optional-part brackets (a value's own brackets, `[encoder,prior]`, kept)."""
    if token.startswith("["):
        token = token[1:]
    while token.endswith("]") and token.count("]") > token.count("["):
        token = token[:-1]
    return token


def variants(line: str) -> list[list[str]]:
    """Token lists of a README line: brackets opened, `...` dropped, positional alternatives expanded, a flag's
    alternatives reduced to the first."""
    tokens = [_unbracket(t) for t in shlex.split(line)]
    tokens = [t for t in tokens if t and t not in ("...", "key=value")]
    out = [[]]
    for i, token in enumerate(tokens):
        after_flag = i > 0 and tokens[i - 1].startswith("--")
        if "|" in token and not token.startswith("'") and not after_flag and "=" not in token:
            out = [[*o, alt] for o in out for alt in token.split("|")]
        else:
            out = [[*o, token.split("|")[0] if "|" in token else token] for o in out]
    return out


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Tiny versions of everything the README's commands name: TFRecords, a prepared split, a trained run, predictions."""
    root = tmp_path_factory.mktemp("readme")
    tfr = root / "tfr"
    assert main(["synth", "--out", str(tfr), "--num-scenes", "3", "--seed", "5"]) == 0
    split = root / "prepared" / "val"
    assert main(["prep", "--input", str(tfr / "*.tfrecord"), "--output", str(split), "--split", "val"]) == 0
    data = make_data_root(root / "data", num_train=4, num_val=2)
    run = root / "run"
    assert main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data, run), "trainer.max_steps=2"]) == 0
    pred = root / "p.npz"
    assert main(["predict", "--ckpt", str(run / "export" / "flows.ckpt"), "--data", str(split), "--out", str(pred)]) == 0
    import numpy as np

    with np.load(pred) as f:
        scenario_id = str(f["scenario_id"][0])
    return {"root": root, "glob": str(tfr / "*.tfrecord"), "split": str(split), "data": str(data), "run": run,
            "ckpt": str(run / "export" / "best.ckpt" if (run / "export" / "best.ckpt").is_file() else run / "export" / "flows.ckpt"),
            "last": str(run / "checkpoints" / "last.ckpt"), "pred": str(pred), "scenario_id": scenario_id, "n": 0}


OUT_SUFFIX = {("synth",): "", ("synth", "oracle"): ".npz", ("prep", "dump"): ".npz", ("predict",): ".npz",
              ("submit",): ".tar.gz", ("plot",): ".png", ("ensemble",): ".ckpt", ("analyze",): "", ("compare",): "",
              ("report",): ""}
COUNTS = {"--num-scenes": "3", "--seed": "1", "--shards": "1", "--samples": "2", "--workers": "1",
          "--shard-index": "0", "--num-shards": "1", "--worst-k": "2", "--random-k": "1"}


def substitute(tokens: list[str], tiny: dict) -> list[str]:
    """The README placeholders replaced by the tiny artefacts (paths, counts) of the same role."""
    command = tuple(tokens[1:3]) if len(tokens) > 2 and tokens[2] in NESTED else tuple(tokens[1:2])

    def fresh(suffix: str = "") -> str:
        tiny["n"] += 1
        return str(tiny["root"] / f"out{tiny['n']}{suffix}")

    out, members = [], iter([tiny["ckpt"], tiny["last"]])
    i = 1
    while i < len(tokens):
        token = tokens[i]
        value = tokens[i + 1] if i + 1 < len(tokens) else None
        if token.startswith("--") and value is not None and not value.startswith("--"):
            flag = token
            if flag in ("--ckpt", "--from"):
                new = tiny["ckpt"]
            elif flag == "--data":
                new = tiny["split"]
            elif flag in ("--scenarios", "--input"):
                new = tiny["glob"]
            elif flag == "--predictions":
                new = tiny["pred"]
            elif flag == "--scenario-id":
                new = tiny["scenario_id"]
            elif flag in ("--output", "--out-dir"):
                new = fresh()
            elif flag == "--out":
                new = fresh(OUT_SUFFIX.get(command, ".out"))
            elif flag in ("--json", "--report"):
                new = fresh(".json")
            elif flag == "--config":
                new = str(REPO_ROOT / value)
            elif flag in COUNTS:
                new = COUNTS[flag]
            elif flag == "--weights" and not re.fullmatch(r"[0-9.,]+", value):
                new = "0.5,0.5"
            else:
                new = value  # names, weights, choices: as the README gives them
            out += [flag, new]
            # a flag with several values (--authors X Y): keep the rest as given
            i += 2
            while i < len(tokens) and not tokens[i].startswith("--") and flag == "--authors":
                out.append(tokens[i])
                i += 1
            continue
        if token.endswith(".ckpt"):
            out.append(next(members))
        elif token == "RUN_DIR":
            out.append(str(tiny["run"]))
        elif token == "SWEEP_DIR":
            out.append(str(tiny.get("sweep", tiny["root"] / "sweep")))  # run_sweep_once makes it before it is needed
        elif token.startswith("data.root="):
            out.append(f"data.root={tiny['data']}")
        elif token.startswith("run.dir="):
            out.append(f"run.dir={fresh()}")
        elif token.startswith("trainer.max_steps="):
            out.append("trainer.max_steps=2")
        else:
            out.append(token)
        i += 1
    return out


def feasible(tokens: list[str]) -> bool:
    """Whether a README line can run on a CPU with tiny data (the paper's 4-GPU recipe and resume lines only parse)."""
    line = " ".join(tokens)
    if "flows_womd" in line or "COMMAND" in line or "--resume" in line:
        return False
    return len(tokens) > 1 and tokens[1] != "--help"


LINES = [v for line in readme_commands() for v in variants(line)]


def test_readme_lists_its_commands():
    commands = {tokens[1] for tokens in LINES}
    for name in ("synth", "prep", "fit", "finetune", "validate", "test", "predict", "metrics", "submit", "plot",
                 "profile", "ensemble", "analyze", "compare", "report"):
        assert name in commands, name
    flags = {t for tokens in LINES for t in tokens if t.startswith("-")}
    for flag in ("-m", "--launcher", "--print-config", "--out-dir", "--worst-k"):
        assert flag in flags, flag


def run_sweep_once(tiny: dict) -> str:
    """A tiny two-run sweep (the README's `fit -m` line makes it when it runs first)."""
    if "sweep" not in tiny:
        sweep = tiny["root"] / "sweep"
        assert main(["fit", "-m", "--config", str(DEMO_CONFIG), *tiny_overrides(Path(tiny["data"]), sweep),
                     "trainer.max_steps=2", "seed=1,2", "--no-progress"]) == 0
        tiny["sweep"] = str(sweep)
    return tiny["sweep"]


@pytest.mark.parametrize("tokens", LINES, ids=[" ".join(t)[:80] for t in LINES])
def test_readme_command_parses(tokens, tiny):
    args = substitute(tokens, tiny)
    if args and args[0] == "COMMAND":
        args[0] = "fit"
    try:
        build_parser().parse_args(args)
    except SystemExit as e:
        pytest.fail(f"README line `{' '.join(tokens)}` does not parse (exit {e.code}): flows {' '.join(args)}")


RUNNABLE = [t for t in LINES if feasible(t)]


@pytest.mark.parametrize("tokens", RUNNABLE, ids=[" ".join(t)[:80] for t in RUNNABLE])
def test_readme_command_runs_on_tiny_data(tokens, tiny):
    if "SWEEP_DIR" in tokens:
        run_sweep_once(tiny)
    args = substitute(tokens, tiny)
    if args[0] == "fit":
        extra = [*TINY_MODEL, *TINY_RUN, *([] if any(a.startswith("trainer.max_steps=") for a in args)
                                           else ["trainer.max_steps=2"])]
        at = args.index("--config") + 2  # beside the line's own overrides: options may follow them
        args[at:at] = extra
    elif args[0] == "finetune":
        args += ["trainer.max_steps=1", f"run.dir={tiny['root'] / ('finetune' + str(tiny['n']))}"]
    elif args[0] == "test":
        args += ["--data", tiny["split"]]  # the run's own data root has no test split
    elif args[0] in ("analyze", "report"):
        args += ["--max-scenes", "2"]
    elif args[0] == "profile":
        args += ["--steps", "1", "--batch-sizes", "1", "--latency-scenes", "1", "--repeats", "1", "--warmup", "0",
                 "--out", str(Path(tiny["root"]) / f"profile{tiny['n']}")]
    elif args[:2] == ["prep", "merge"]:
        # merge the jobs of a split prepared in one job (the README's --shard-index jobs, n = 1)
        out = args[args.index("--output") + 1]
        assert main(["prep", "--input", tiny["glob"], "--output", out, "--split", "val"]) == 0
    assert main(args) == 0, f"README line `{' '.join(tokens)}` failed as: flows {' '.join(args)}"
    if args[:2] == ["fit", "-m"]:
        sweep = next(a.split("=", 1)[1] for a in args if a.startswith("run.dir="))
        assert (Path(sweep) / "sweep.json").is_file()
        tiny.setdefault("sweep", sweep)
