"""Hostile but realistic input: every probe is one line on stderr and exit 2, and runs no code.

The probes of the security review: environment specs that would import and call code from a
file the user was handed (the marker files they would create must never appear), two writers
in one run folder, values that validate field by field but cannot train, small inputs that
would take unbounded time or memory, and files that used to end in a traceback. The fake
backend stands in for training where the probe is about the host side.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from opeb_cli import run_lock
from opeb_cli.app import app
from opeb_cli.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from opeb_cli.config import Config

SMOKE = ["train", "--preset", "smoke", "--backend", "jax"]
PLUGIN_DIR = Path(__file__).parent / "plugin_pkg"


def assert_one_line_error(result, *expected: str) -> str:
    """Exit code 2, one ``error:`` line on stderr naming the problem, no traceback."""
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for text in expected:
        assert text in lines[0], lines[0]
    assert "Traceback" not in result.output
    return lines[0]


@pytest.fixture
def marker_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A module ``opeb_marker_mod`` on ``sys.path`` that creates a marker file when imported."""
    marker = tmp_path / "IMPORTED"
    folder = tmp_path / "modules"
    folder.mkdir()
    (folder / "opeb_marker_mod.py").write_text(
        f"from pathlib import Path\nPath({str(marker)!r}).touch()\ndef make(**kw):\n    return 1\n"
    )
    monkeypatch.syspath_prepend(str(folder))
    sys.modules.pop("opeb_marker_mod", None)
    yield marker
    sys.modules.pop("opeb_marker_mod", None)


def shell_spec(marker: Path) -> str:
    """The review's probe: an environment spec that runs a shell command when "built"."""
    return f"subprocess:getoutput?cmd=touch {marker}"


def evil_checkpoint(folder: Path, env: str) -> Path:
    """A well-formed checkpoint whose config names the environment ``env``."""
    config = Config().model_dump(mode="json")
    config["env"] = env
    meta = {"config": config, "env": env, "backend": "jax", "algo": "opeb",
            "estimator": "pathwise", "counters": {"updates": 3}}
    arrays = {"policy.theta": np.zeros(4, np.float32),
              "skill_side.log_side": np.zeros((), np.float32)}
    return save_checkpoint(folder / "run.ckpt", Checkpoint(meta, arrays))


# --- 1. code runs only where the user asked for it ----------------------------------------


def test_a_config_file_naming_a_shell_command_runs_nothing(runner, workdir) -> None:
    marker = workdir / "PWNED"
    (workdir / "evil.yaml").write_text(f'env: "{shell_spec(marker)}"\n')
    result = runner.invoke(app, ["train", "--config", "evil.yaml"])
    assert_one_line_error(result, "would import the Python module 'subprocess'", "--trust-env")
    assert not marker.exists()
    assert not (workdir / "runs").exists()


@pytest.mark.parametrize(
    "command",
    [["eval", "{run}"], ["viz", "entropies", "{run}"], ["train", "--resume", "{run}"],
     ["report", "--from", "{parent}"]],
    ids=["eval", "viz", "resume", "report-from"],
)
def test_a_checkpoint_naming_a_shell_command_runs_nothing(runner, workdir, command) -> None:
    marker = workdir / "PWNED"
    run = workdir / "shared" / "run"
    evil_checkpoint(run, shell_spec(marker))
    args = [part.format(run=run, parent=run.parent) for part in command]
    result = runner.invoke(app, args)
    assert_one_line_error(result, "would import the Python module 'subprocess'")
    assert not marker.exists()


def test_seeds_refuse_a_shell_command_from_a_file(runner, workdir) -> None:
    marker = workdir / "PWNED"
    (workdir / "evil.yaml").write_text(f'env: "{shell_spec(marker)}"\n')
    fresh = runner.invoke(app, ["train", "--seeds", "0-1", "--config", "evil.yaml", "--out", "r"])
    assert_one_line_error(fresh, "would import the Python module 'subprocess'")
    assert not (workdir / "r").exists()
    run = workdir / "handed"  # a seed folder someone handed over, its shared config rewritten
    (run / "seed-0").mkdir(parents=True)
    (run / "seeds.json").write_text(json.dumps({"format": "opeb-seeds", "version": 1,
                                                "seeds": [0]}))
    (run / "config.yaml").write_text(f'env: "{shell_spec(marker)}"\n')
    resumed = runner.invoke(app, ["train", "--resume", str(run)])
    assert_one_line_error(resumed, "would import the Python module 'subprocess'")
    assert not marker.exists()


def test_set_env_from_a_copied_command_is_refused_too(runner, workdir) -> None:
    marker = workdir / "PWNED"
    result = runner.invoke(app, [*SMOKE, "--set", f"env={shell_spec(marker)}"])
    assert_one_line_error(result, "pass --env with it")
    assert not marker.exists()


@pytest.mark.parametrize(
    "spec", ["opeb_marker_mod:make", "gym:opeb_marker_mod:Env-v0"], ids=["import-path", "gym-id"]
)
def test_no_module_is_imported_from_a_file(runner, workdir, marker_module, spec) -> None:
    (workdir / "evil.yaml").write_text(f'env: "{spec}"\n')
    result = runner.invoke(app, ["train", "--config", "evil.yaml"])
    assert_one_line_error(result, "opeb_marker_mod")
    assert not marker_module.exists()


def test_trust_env_and_env_allow_what_the_user_names(
    runner, workdir, fake_backend, monkeypatch
) -> None:
    monkeypatch.syspath_prepend(str(PLUGIN_DIR))
    spec = "opeb_toy_plugin:make_line?n=3"
    trained = runner.invoke(app, [*SMOKE, "--env", spec, "--set", "budget.updates=2",
                                  "--out", "toy"])
    assert trained.exit_code == 0, trained.output
    (workdir / "toy.yaml").write_text(f'env: "{spec}"\n')
    refused = runner.invoke(app, [*SMOKE, "--config", "toy.yaml", "--out", "again"])
    assert_one_line_error(refused, "opeb_toy_plugin")
    allowed = runner.invoke(app, [*SMOKE, "--config", "toy.yaml", "--out", "again",
                                  "--set", "budget.updates=2", "--trust-env"])
    assert allowed.exit_code == 0, allowed.output


def test_envs_check_imports_only_what_it_is_given(runner, workdir, marker_module) -> None:
    result = runner.invoke(app, ["envs", "check", "four-rooms"])
    assert result.exit_code == 0, result.output
    assert not marker_module.exists()


# --- 2. one writer per run folder --------------------------------------------------------


def test_a_second_writer_is_refused_naming_the_holder(runner, workdir, fake_backend) -> None:
    first = runner.invoke(app, [*SMOKE, "--set", "budget.updates=30", "--set",
                                "logging.log_every=5", "--out", "run"])
    assert first.exit_code == 0, first.output
    before = (workdir / "run" / "metrics.jsonl").read_text()
    with run_lock.acquire(workdir / "run"):  # a training in progress (the kernel's flock)
        again = runner.invoke(app, ["train", "--resume", "run", "--set", "budget.updates=60"])
        message = assert_one_line_error(again, "is being trained by process", str(os.getpid()))
        assert "run" in message
        shown = runner.invoke(app, ["viz", "entropies", "run"])
        assert_one_line_error(shown, "is being trained", "--out")
    assert (workdir / "run" / "metrics.jsonl").read_text() == before
    resumed = runner.invoke(app, ["train", "--resume", "run", "--set", "budget.updates=60"])
    assert resumed.exit_code == 0, resumed.output
    updates = [json.loads(line)["updates"]
               for line in (workdir / "run" / "metrics.jsonl").read_text().splitlines()]
    assert updates == sorted(set(updates)) == list(range(5, 61, 5))


def test_a_killed_writer_leaves_no_stale_lock(workdir) -> None:
    run = workdir / "run"
    run.mkdir()
    child = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from pathlib import Path; "
         "from opeb_cli import run_lock; run_lock.acquire(Path(sys.argv[1])); "
         "print('held', flush=True); time.sleep(60)", str(run)],
        stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[1],
    )
    try:
        assert child.stdout.readline().strip() == "held"
        assert run_lock.holder(run) == child.pid
        with pytest.raises(run_lock.RunLockError, match=f"process {child.pid}"):
            run_lock.acquire(run)
    finally:
        child.kill()
        child.wait()
    assert run_lock.holder(run) is None
    run_lock.acquire(run).release()


def test_viz_without_argument_takes_the_latest_finished_run_only(
    runner, workdir, make_checkpoint, monkeypatch
) -> None:
    runs = workdir / "runs"
    older = make_checkpoint("runs/older")
    busy = make_checkpoint("runs/busy")
    make_checkpoint("runs/deep/inside/it")  # not a run folder of runs/: never picked
    os.utime(older, (1, 1))
    calls = []
    monkeypatch.setattr("opeb_cli.plots.draw_entropies",
                        lambda skillset, out, seed: calls.append(out) or out)
    with run_lock.acquire(busy.parent):
        result = runner.invoke(app, ["viz", "entropies"])
    assert result.exit_code == 0, result.output
    assert f"using the latest run: {Path('runs') / 'older' / 'run.ckpt'}" in result.output
    assert [path.resolve() for path in calls] == [runs.resolve() / "older" / "entropies.png"]


def test_eval_writes_no_eval_json_into_a_training_run(
    runner, workdir, make_checkpoint, short_fits
) -> None:
    ckpt = make_checkpoint("runs/busy")
    with run_lock.acquire(ckpt.parent):
        result = runner.invoke(app, ["eval", str(ckpt), "--samples", "200", "--json"])
    assert result.exit_code == 0, result.output
    assert "is being trained" in result.stderr
    assert not (ckpt.parent / "eval.json").exists()


# --- 4. values that validate but could not train -----------------------------------------


@pytest.mark.parametrize(
    ("sets", "expected"),
    [
        (["policy.hidden=[0]"], "policy.hidden.0"),
        (["reward.hidden=[0,0]"], "reward.hidden.0"),
        (["policy.hidden=[-3]"], "greater than or equal to 1"),
        (["skill_side.minimum=5"], "minimum <= initial <= maximum"),
        (["skill_side.maximum=0.5"], "minimum <= initial <= maximum"),
        (["budget.updates=2147483647"], "budget.updates may be at most"),
        (["policy.batch=2147483648"], "policy.batch"),
        (["reward.batch=1e10"], "reward.batch"),
        (["reward.batch=10000000000"], "less than or equal to"),
        (["reward.kl_critics=100000"], "reward.kl_critics"),
        (["budget.updates=true"], "not a boolean"),
        (["policy.hidden=[true]"], "not a boolean"),
        (["policy.batch=16000000", "policy.hidden=[16000]"], "GiB of memory"),
        (["reward.kl_critics=1024", "reward.batch=1000000"], "reward.kl_critics x reward.batch"),
    ],
)
def test_values_that_cannot_train_are_refused_before_the_folder(
    runner, workdir, fake_backend, sets, expected
) -> None:
    args = [*SMOKE, "--out", "run"]
    for item in sets:
        args += ["--set", item]
    assert_one_line_error(runner.invoke(app, args), expected)
    assert not (workdir / "run").exists()
    assert fake_backend.seen == []


def test_duplicate_yaml_keys_are_refused(runner, workdir) -> None:
    (workdir / "twice.yaml").write_text("reward:\n  batch: 64\n  batch: 32\n")
    result = runner.invoke(app, [*SMOKE, "--config", "twice.yaml", "--out", "run"])
    assert_one_line_error(result, "'batch' appears twice")
    assert not (workdir / "run").exists()


# --- 5. bounded work for any input --------------------------------------------------------


# Runs one opeb command as its only child and reports that child's own resource use.
_MEASURE = """
import json, resource, subprocess, sys
done = subprocess.run([sys.executable, "-m", "opeb_cli", *sys.argv[2:]], capture_output=True)
use = resource.getrusage(resource.RUSAGE_CHILDREN)
sys.stdout.buffer.write(done.stdout)
sys.stderr.buffer.write(done.stderr)
with open(sys.argv[1], "w") as out:
    json.dump({"cpu": use.ru_utime + use.ru_stime, "kib": use.ru_maxrss}, out)
sys.exit(done.returncode)
"""


def run_cli(args: list[str], cwd: Path) -> tuple:
    """Run ``opeb`` in a child; return it, its CPU seconds and its peak memory in MiB.

    CPU seconds, not wall seconds: the time the command itself took, whatever else the machine
    (another test worker) is doing. Both are the command's own, measured by a parent that has
    no other child.
    """
    usage = cwd / "usage.json"
    done = subprocess.run(
        [sys.executable, "-c", _MEASURE, str(usage), *args], cwd=cwd, capture_output=True,
        text=True, timeout=60,
    )
    measured = json.loads(usage.read_text())
    return done, measured["cpu"], measured["kib"] / 1024


def assert_one_line_child(done, *expected: str) -> None:
    assert done.returncode == 2, (done.stdout, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), done.stderr
    for text in expected:
        assert text in lines[0], lines[0]


def alias_bomb(levels: int) -> str:
    lines = ['  a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for level in range(1, levels):
        refs = ", ".join([f"*a{level - 1}"] * 9)
        lines.append(f"  a{level}: &a{level} [{refs}]")
    return "description:\n" + "\n".join(lines) + "\n"


def test_an_alias_bomb_is_refused_quickly(tmp_path: Path) -> None:
    (tmp_path / "bomb.yaml").write_text(alias_bomb(11))
    done, seconds, mib = run_cli(["train", "--config", "bomb.yaml", "--out", "run"], tmp_path)
    assert_one_line_child(done, "expands to more than")
    assert seconds < 5 and mib < 500, (seconds, mib)
    assert not (tmp_path / "run").exists()


def test_eval_of_a_device_file_is_refused_quickly(tmp_path: Path) -> None:
    done, seconds, mib = run_cli(["eval", "/dev/zero"], tmp_path)
    assert_one_line_child(done, "not a regular file")
    assert seconds < 5 and mib < 500, (seconds, mib)


def test_a_billion_samples_are_refused_quickly(tmp_path: Path, make_checkpoint) -> None:
    ckpt = make_checkpoint()
    done, seconds, mib = run_cli(["eval", str(ckpt), "--samples", "1000000000"], tmp_path)
    assert_one_line_child(done, "--samples")
    assert seconds < 5 and mib < 500, (seconds, mib)
    assert not (ckpt.parent / "eval.json").exists()


def test_eval_loses_no_result_to_its_dump(runner, make_checkpoint, tmp_path: Path) -> None:
    ckpt = make_checkpoint()
    (tmp_path / "a-file").write_text("")
    refused = runner.invoke(app, ["eval", str(ckpt), "--samples", "200", "--dump",
                                  str(tmp_path / "a-file" / "samples.npz")])
    assert_one_line_error(refused, "samples.npz")
    assert not (ckpt.parent / "eval.json").exists()  # refused before the evaluation started


def test_a_checkpoint_that_inflates_is_refused(tmp_path: Path, make_checkpoint) -> None:
    import zipfile

    bomb = tmp_path / "bomb.ckpt"
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("__meta__.npy", b"\0" * (50 << 20))
    from opeb_cli.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="claim"):
        load_checkpoint(bomb)


# --- 6. tracebacks that are now one line ----------------------------------------------------


@pytest.mark.parametrize(
    "out", ["/proc/opeb-run", "{file}/run", "{readonly}/run"], ids=["proc", "under-file", "ro"]
)
def test_an_unwritable_out_is_one_line(runner, workdir, fake_backend, out) -> None:
    (workdir / "a-file").write_text("")
    readonly = workdir / "ro"
    if "{readonly}" in out:
        readonly.mkdir()
        os.chmod(readonly, 0o555)
        if os.access(readonly, os.W_OK):
            pytest.skip("running as root: a mode does not make a folder read-only")
    path = out.format(file=workdir / "a-file", readonly=readonly)
    result = runner.invoke(app, [*SMOKE, "--out", path])
    assert_one_line_error(result, "cannot be made")
    assert fake_backend.seen == []


def test_an_unwritable_runs_folder_is_one_line(runner, workdir, fake_backend, monkeypatch) -> None:
    monkeypatch.setenv("OPEB_RUNS_DIR", "/proc")
    assert_one_line_error(runner.invoke(app, SMOKE), "cannot be made")


@pytest.fixture
def read_only_run(workdir: Path, runner, fake_backend):
    """A finished fake run, then bind-mounted read-only (skipped where mounts are not allowed)."""
    made = runner.invoke(app, [*SMOKE, "--set", "budget.updates=10", "--out", "run"])
    assert made.exit_code == 0, made.output
    run = workdir / "run"
    bind = subprocess.run(["mount", "--bind", str(run), str(run)], capture_output=True)
    if bind.returncode != 0:
        pytest.skip("cannot bind-mount here")
    remount = subprocess.run(["mount", "-o", "remount,ro,bind", str(run)], capture_output=True)
    try:
        if remount.returncode != 0:
            pytest.skip("cannot remount read-only here")
        yield run
    finally:
        subprocess.run(["umount", str(run)], capture_output=True)


def test_resume_in_a_read_only_folder_is_one_line(runner, read_only_run) -> None:
    result = runner.invoke(app, ["train", "--resume", str(read_only_run),
                                 "--set", "budget.updates=20"])
    assert_one_line_error(result, "cannot be written")


def rewrite(path: Path, **arrays_or_counters) -> Path:
    checkpoint = load_checkpoint(path)
    counters = arrays_or_counters.pop("counters", None)
    checkpoint.arrays.update(arrays_or_counters)
    meta = dict(checkpoint.meta)
    if counters is not None:
        meta["counters"] = {**meta["counters"], **counters}
    return save_checkpoint(path, Checkpoint(meta, checkpoint.arrays))


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ({"policy.theta": "nan"}, "NaN or infinite"),
        ({"skill_side.log_side": np.asarray(80.0, np.float32)}, "lies outside"),
        ({"counters": {"updates": "abc"}}, "not a whole number"),
        ({"counters": {"train_seconds": -1}}, "seconds"),
    ],
    ids=["nan-theta", "huge-log-side", "updates-abc", "negative-seconds"],
)
@pytest.mark.parametrize("command", ["eval", "resume"])
def test_a_damaged_checkpoint_is_one_line(
    runner, make_checkpoint, change, expected, command
) -> None:
    path = make_checkpoint()
    change = dict(change)
    if change.get("policy.theta") == "nan":
        theta = load_checkpoint(path).arrays["policy.theta"].copy()
        theta[0] = np.nan
        change["policy.theta"] = theta
    rewrite(path, **change)
    args = (["eval", str(path), "--samples", "200"] if command == "eval"
            else ["train", "--resume", str(path.parent), "--set", "budget.updates=9"])
    assert_one_line_error(runner.invoke(app, args), expected)


# --- the whole space of configs -----------------------------------------------------------

NUMBERS = st.one_of(
    st.integers(1, 6),  # mostly values that train, then the edges and the junk
    st.integers(1, 6),
    st.integers(-3, 6),
    st.sampled_from([0, 1, 2**31, 10**12, 0.5, -0.5, 1e-9]),
    st.booleans(),
    st.text(max_size=3),
)
KEYS = [
    "policy.batch", "policy.steps_per_update", "policy.init_scale", "reward.batch",
    "reward.inner_steps", "reward.kl_critics", "reward.latent_dim", "interaction.skills_per_phase",
    "interaction.replay_capacity", "interaction.recent_fraction", "skill_side.initial",
    "skill_side.minimum", "skill_side.noise", "per_parameter.noise",
]
WIDTHS = st.lists(st.one_of(st.integers(-1, 4), st.booleans()), max_size=2)


@settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    values=st.dictionaries(st.sampled_from(KEYS), NUMBERS, max_size=3),
    hidden=st.one_of(st.none(), WIDTHS),
)
def test_any_config_trains_one_update_or_is_one_line(tmp_path_factory, values, hidden) -> None:
    """A config either trains one real update (torch backend: no compilation) or is refused.

    The per-parameter estimator's keys are validated here too; its one update (a copy of every
    reward function per policy parameter) costs too much for a property test.
    """
    pytest.importorskip("torch")
    os.environ["OPEB_TORCH_COMPILE"] = "0"  # eager: a compilation per drawn shape costs ~15 s
    folder = tmp_path_factory.mktemp("any") / "run"
    args = ["train", "--preset", "smoke", "--backend", "torch", "--out", str(folder),
            "--set", "budget.updates=1", "--set", "logging.quick_eval_every=1000"]
    for key, value in values.items():
        args += ["--set", f"{key}={json.dumps(value)}"]
    if hidden is not None:
        args += ["--set", f"policy.hidden={json.dumps(hidden)}"]
    try:
        result = CliRunner().invoke(app, args)
    finally:
        os.environ.pop("OPEB_TORCH_COMPILE", None)
    event(f"exit code {result.exit_code}")
    if result.exit_code == 0:
        assert (folder / "run.ckpt").is_file()
        assert load_checkpoint(folder).counters["updates"] == 1
        return
    assert result.exit_code in (1, 2), result.output  # refused, or training stopped (non-finite)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.output
    if result.exit_code == 2:
        assert not folder.exists()


def test_the_alias_bomb_helper_is_a_real_bomb() -> None:
    """The probe above must stay a bomb: its expansion is 9^11 strings."""
    import yaml

    data = yaml.safe_load(textwrap.dedent(alias_bomb(3)))
    assert len(data["description"]["a2"]) == 9
    assert len(data["description"]["a2"][0]) == 9
