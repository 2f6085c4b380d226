"""The `sqs` command line: --help everywhere, exit 0 / 1 / 2, and each verb doing its job."""

import subprocess
import sys
from pathlib import Path

import pytest
from ray import cloudpickle

from sqs.cli import main
from sqs.pipeline.outputs import Output

cloudpickle.register_pickle_by_value(sys.modules[__name__])  # toy stages travel to Ray workers by value


def emit(ctx, p: dict, **inputs: Output) -> dict:
    if p.get("fail"):
        raise RuntimeError(f"{ctx.node.id} was told to fail")
    upstream = sum(int((up.dir() / "n.txt").read_text()) for up in inputs.values())
    (ctx.out / "n.txt").write_text(str(p.get("n", 1) + upstream))
    return {}


TOY = {"emit": emit}
PIPELINE = """
name = "clitoy"
[stages.a]
kind = "emit"
[stages.b]
kind = "emit"
inputs = ["a"]
[stages.c]
kind = "emit"
inputs = ["b"]
variants = ["x", "y"]
"""


@pytest.fixture
def toy(tmp_path):
    path = tmp_path / "toy.toml"
    path.write_text(PIPELINE)
    return str(path), str(tmp_path / "root")


def status_of(capsys, *argv):
    assert main(["status", *argv], stages=TOY) == 0
    lines = capsys.readouterr().out.splitlines()[2:]
    return {line.split()[0]: line.split()[1] for line in lines}


@pytest.mark.parametrize("verb", ["synth", "ingest", "run", "stage", "status", "verify", "graph"])
def test_every_verb_has_help(verb, capsys):
    with pytest.raises(SystemExit) as done:
        main([verb, "--help"])
    assert done.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: sqs {verb}")


@pytest.mark.parametrize("argv", [
    [], ["bogus"], ["run"], ["stage", "a"], ["synth"], ["synth", "--out", "x", "--image-size", "90by160"],
    ["synth", "--out", "x", "--scenes", "0"], ["ingest", "--source", "a", "--format", "mcap2", "--out", "b"],
])
def test_bad_arguments_exit_2(argv):
    with pytest.raises(SystemExit) as done:
        main(argv)
    assert done.value.code == 2


def test_a_wrong_pipeline_file_or_override_exits_2_naming_it(toy, tmp_path, capsys):
    path, root = toy
    assert main(["run", str(tmp_path / "missing.toml")], stages=TOY) == 2
    assert "missing.toml: no such pipeline file" in capsys.readouterr().err
    assert main(["run", path, "--root", root, "--set", "nope.n=1"], stages=TOY) == 2
    assert "no stage 'nope'" in capsys.readouterr().err
    assert main(["run", path, "--root", root, "--only", "d"], stages=TOY) == 2
    assert main(["status", path, "--set", "a.n"], stages=TOY) == 2
    assert main(["stage", "c", "-p", path, "--root", root], stages=TOY) == 2  # two branches: name one
    assert "c[x], c[y]" in capsys.readouterr().err


def test_run_status_and_stage_on_a_toy_pipeline(ray_session, toy, capsys):
    path, root = toy
    assert status_of(capsys, path, "--root", root) == {n: "missing" for n in ["a", "b", "c[x]", "c[y]"]}
    assert main(["run", path, "--root", root], stages=TOY) == 0
    assert "4 stage(s) computed, 0 cached" in capsys.readouterr().out
    assert status_of(capsys, path, "--root", root) == {n: "done" for n in ["a", "b", "c[x]", "c[y]"]}
    assert status_of(capsys, path, "--root", root, "--set", "b.n=5") == {
        "a": "done", "b": "stale", "c[x]": "stale", "c[y]": "stale"}

    assert main(["run", path, "--root", root, "--set", "b.fail=true"], stages=TOY) == 1
    err = capsys.readouterr().err
    assert "stage b failed: RuntimeError: b was told to fail" in err and "b.log" in err
    assert status_of(capsys, path, "--root", root, "--set", "b.fail=true") == {
        "a": "cached", "b": "failed", "c[x]": "stale", "c[y]": "stale"}  # c has outputs of the first run

    assert main(["stage", "c[y]", "-p", path, "--root", root], stages=TOY) == 0
    assert "c[y]: finished" in capsys.readouterr().out
    assert main(["stage", "b", "-p", path, "--root", root, "--set", "b.fail=true"], stages=TOY) == 1
    assert "stage b failed" in capsys.readouterr().err


def test_synth_then_ingest_with_and_without_strict(ray_session, tmp_path, capsys):
    syn, out = tmp_path / "syn", tmp_path / "ing"
    assert main(["synth", "--out", str(syn), "--scenes", "1", "--samples-per-scene", "2",
                 "--image-size", "90x160"]) == 0
    assert 'synth: 2 keyframes (1 scenes x 2)' in capsys.readouterr().out
    next(syn.glob("samples/CAM_FRONT/*.jpg")).unlink()  # one sample loses an image: it is quarantined
    ingest = ["ingest", "--source", str(syn), "--format", "nuscenes", "--out", str(out), "--image-size", "64x176",
              "--shard-size", "8", "--occupancy-root", str(syn / "surroundocc" / "samples")]
    assert main(ingest) == 0
    assert "1 inputs quarantined" in capsys.readouterr().err
    assert (out / "samples.parquet").exists() and (out / "quarantine.parquet").exists()
    assert main(ingest + ["--strict"]) == 1
    assert "CAM_FRONT" in capsys.readouterr().err  # names the missing file
    assert main(["ingest", "--source", str(tmp_path / "nowhere"), "--format", "nuscenes", "--out", str(out)]) == 1
    assert "nowhere" in capsys.readouterr().err


def test_the_module_entry_point_exits_with_the_documented_codes():
    run = lambda *a: subprocess.run([sys.executable, "-m", "sqs.cli", *a], capture_output=True, text=True,
                                    cwd=Path(__file__).resolve().parents[1])
    assert run("--help").returncode == 0
    assert run("run").returncode == 2
    assert run("status", "pipelines/smoke.toml", "--set", "ingest.shard_size=x").returncode == 2
