"""The command line's help: ``msmem --help`` (and its subcommands' help) parses arguments before anything heavy
is imported, so it never loads JAX or MuJoCo, is plain text and shows the defaults; the commands' errors (one
line on stderr, a non-zero exit, no traceback unless MSMEM_DEBUG=1; data jobs refuse an existing dataset before
any work); and the lazy package namespace (``msmem_jax.GridSpec`` etc.)."""

import os
import subprocess
import sys

import pytest

import cli_probe  # tests/: msmem in a fresh interpreter, with the heavy modules it loaded

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HEAVY = cli_probe.HEAVY


def _env():
  return cli_probe.env()


#: Every msmem subcommand (each takes --help).
SUBCOMMANDS = (["run"], ["generate"], ["generate", "grasps"], ["generate", "maps"], ["generate", "actions"], ["evaluate"],
               ["evaluate", "mapping"], ["evaluate", "table1"], ["evaluate", "grasps"], ["evaluate", "predictors"],
               ["evaluate", "certainty"],
               ["train"],
               ["train", "observation"], ["train", "fevmf"], ["train", "push"], ["train", "push-objects"], ["train", "grasp"], ["train", "export"],
               ["map"])
#: The groups: their help lists commands, not options.
GROUPS = (["generate"], ["evaluate"], ["train"])


@pytest.mark.parametrize("argv", [["--help"]] + [c + ["--help"] for c in SUBCOMMANDS], ids=" ".join)
def test_help_imports_neither_jax_nor_mujoco(argv):
  proc, last = cli_probe.probe(argv)
  assert proc.returncode == 0, proc.stderr
  assert proc.stdout.startswith("usage: msmem " + " ".join(argv[:-1])), proc.stdout
  for markup in ("``", ":func:", ":class:", ":mod:", ":meth:", ":attr:", ".. "):  # plain text, no reST markup
    assert markup not in proc.stdout, markup
  if argv[:-1] and argv[:-1] not in GROUPS:  # the commands with options show their defaults and error rules
    assert "(default: " in proc.stdout
  if argv[:-1] not in GROUPS:
    assert "MSMEM_DEBUG=1" in proc.stdout and "exit status 2" in proc.stdout
  assert last == "PROBE 0 []"


def test_installed_entry_point_help_imports_no_jax():
  """The ``msmem`` console script itself, under ``-X importtime`` (every imported module is listed on stderr)."""
  script = os.path.join(os.path.dirname(sys.executable), "msmem")
  if not os.path.isfile(script):
    pytest.skip(f"no msmem console script next to {sys.executable} (package not installed with pip)")
  proc = subprocess.run([sys.executable, "-X", "importtime", script, "--help"], cwd=ROOT, env=_env(),
                        capture_output=True, text=True, check=False)
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert proc.stdout.startswith("usage: msmem") and "generate" in proc.stdout
  imported = {line.rsplit("|", 1)[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
  assert "msmem_jax.cli" in imported  # the listing is complete enough to contain the entry point's module
  assert not imported & set(HEAVY), sorted(imported & set(HEAVY))


def test_lazy_package_namespace():
  import msmem_jax as mm  # pylint: disable=import-outside-toplevel
  from msmem_jax import belief, geometry, info_gain  # pylint: disable=import-outside-toplevel

  assert mm.GridSpec is geometry.GridSpec and mm.vpp is info_gain.vpp and mm.Belief is belief.Belief
  assert mm.info_gain is info_gain and mm.all_view_gains is info_gain.all_view_gains
  for name in mm.__all__:
    assert getattr(mm, name) is not None, name
  assert set(mm.__all__) <= set(dir(mm))
  with pytest.raises(AttributeError, match="no_such_name"):
    mm.no_such_name  # pylint: disable=pointless-statement


# ------------------------------------------------------------------------------------- help: defaults
def _job_parsers():
  """``{prog: parser}`` of every msmem command that takes options (the data jobs parse their own)."""
  import argparse  # pylint: disable=import-outside-toplevel

  from msmem_jax import cli  # pylint: disable=import-outside-toplevel
  from msmem_jax.data import action_cli, generate_cli, map_cli  # pylint: disable=import-outside-toplevel

  out, todo = {}, [cli._parser()]  # pylint: disable=protected-access
  while todo:
    p = todo.pop()
    out[p.prog] = p
    for a in p._actions:  # pylint: disable=protected-access
      if isinstance(a, argparse._SubParsersAction):  # pylint: disable=protected-access
        todo.extend(a.choices.values())
  out["msmem generate grasps"] = generate_cli._parser()  # pylint: disable=protected-access
  out["msmem generate maps"] = map_cli.parser()
  out["msmem generate actions"] = action_cli.parser()
  return out


def test_every_option_with_a_value_states_its_default_or_that_it_is_required():
  missing = []
  for prog, parser in _job_parsers().items():
    for a in parser._actions:  # pylint: disable=protected-access
      if a.option_strings and a.nargs != 0 and a.help is not None:  # takes a value (not a flag or --help)
        text = a.help % dict(default=a.default)
        if "default" not in text and "required" not in text and not a.required:
          missing.append(f"{prog} {a.option_strings[0]}: {text}")
  assert len(_job_parsers()) == len(SUBCOMMANDS) + 1 and not missing, "\n".join(missing)  # + msmem itself


# ------------------------------------------------------------------------ errors: one line, no traceback
def _unwritable(tmp_path):
  """A folder path no process can create, root included: its parent is a regular file."""
  (tmp_path / "a_file").write_text("")
  return str(tmp_path / "a_file" / "out")


def _commands(tmp_path, bad):
  data = tmp_path / "maps"
  data.mkdir()
  (data / "manifest.json").write_text("{}")  # enough for msmem train observation's check of --data
  return {"run": ["run", "--preset", "tiny", "--out", bad, "--cache", ""],
          "generate grasps": ["generate", "grasps", "--out", bad, "--preset", "tiny"],
          "generate maps": ["generate", "maps", "--out", bad, "--preset", "tiny"],
          "evaluate mapping": ["evaluate", "mapping", "--preset", "tiny", "--json", os.path.join(bad, "r.json")],
          "train observation": ["train", "observation", "--data", str(data), "--out", bad, "--preset", "tiny"],
          "train export": ["train", "export", "--run", str(data), "--out", bad],
          "map": ["map", "--frames", os.path.join(ROOT, "assets", "frames_example"), "--out", bad]}


@pytest.mark.parametrize("command", ["run", "generate grasps", "generate maps", "evaluate mapping",
                                     "train observation", "train export", "map"])
def test_an_unwritable_output_path_is_refused_in_one_line_before_jax_loads(tmp_path, command):
  bad = _unwritable(tmp_path)
  proc, last = cli_probe.probe(_commands(tmp_path, bad)[command])
  assert last == "PROBE 2 []", proc.stderr  # status 2, and refused before JAX (or anything heavy) loaded
  assert "Traceback" not in proc.stderr
  lines = proc.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith(f"msmem {command}: error: "), proc.stderr
  assert bad in lines[0] and ("--out" in lines[0] or "--json" in lines[0])


def test_the_console_command_exits_non_zero_with_one_line(tmp_path):
  """The issue's example, ``msmem run --out <unwritable>``, as a real process: its exit status and stderr."""
  bad = _unwritable(tmp_path)
  proc = subprocess.run([sys.executable, "-m", "msmem_jax.cli", "run", "--out", bad], cwd=ROOT, env=_env(),
                        capture_output=True, text=True, check=False)
  assert proc.returncode == 2 and proc.stdout == ""
  assert proc.stderr.strip() == f"msmem run: error: --out {bad}: cannot create the folder (not a directory)"


def test_msmem_debug_re_raises_with_the_traceback(tmp_path, monkeypatch):
  from msmem_jax import cli  # pylint: disable=import-outside-toplevel

  bad = _unwritable(tmp_path)
  monkeypatch.setenv("MSMEM_DEBUG", "1")
  with pytest.raises(cli.UsageError, match="cannot create the folder"):
    cli.main(["run", "--out", bad])
  proc = subprocess.run([sys.executable, "-m", "msmem_jax.cli", "run", "--out", bad], cwd=ROOT,
                        env=dict(_env(), MSMEM_DEBUG="1"), capture_output=True, text=True, check=False)
  assert proc.returncode != 0 and "Traceback" in proc.stderr and "UsageError" in proc.stderr


@pytest.mark.parametrize("error, status", [(ValueError("steps: bad\nvalue"), 2),
                                           (OSError(28, "No space left on device", "/x/summary.json"), 1),
                                           (KeyboardInterrupt(), 130), (TypeError("a bug"), None)],
                         ids=["ValueError", "OSError", "interrupt", "bug"])
def test_library_errors_become_one_line_and_bugs_keep_their_traceback(monkeypatch, capsys, error, status):
  from msmem_jax import cli  # pylint: disable=import-outside-toplevel

  def run_episodes(*args, **kwargs):
    raise error

  monkeypatch.setattr(cli, "run_episodes", run_episodes)
  argv = ["run", "--preset", "tiny", "--out", "", "--cache", ""]
  if status is None:
    with pytest.raises(TypeError, match="a bug"):
      cli.main(argv)
    return
  assert cli.main(argv) == status
  err = capsys.readouterr().err.strip().splitlines()
  want = {2: "msmem run: error: steps: bad value", 1: "msmem run: error: No space left on device: /x/summary.json",
          130: "msmem run: interrupted"}[status]
  assert err == [want]


# ---------------------------------------------------------------- data jobs: an existing dataset, --resume
def _dataset(root, part=None):
  """A finished toy dataset (or one part of two) in ``root``: what a re-run of a data job finds there."""
  import numpy as np  # pylint: disable=import-outside-toplevel

  from msmem_jax.data import shards as S  # pylint: disable=import-outside-toplevel

  S.write_shards(str(root), S.ShardJob("toy", 2, 0), lambda i: dict(x=np.zeros(3)), progress=False, part=part)
  return str(root)


def _no_scene_work(monkeypatch):
  """Every function that makes scenes or shards of the two data jobs now raises: a test passes only if the job
  stopped before any of them ran."""
  from msmem_jax.data import grasp_data, map_data  # pylint: disable=import-outside-toplevel
  from msmem_jax.sim import scene  # pylint: disable=import-outside-toplevel

  def forbidden(*args, **kwargs):
    raise AssertionError("scene generation ran before the existing dataset was refused")

  for module, names in ((grasp_data, ("generate_grasp_data", "build_resources", "make_shard", "sample_scene")),
                        (map_data, ("generate_map_data", "make_shard", "settled_scene")),
                        (scene, ("sample_scene",))):
    for name in names:
      monkeypatch.setattr(module, name, forbidden)


@pytest.mark.parametrize("job, part", [("grasps", None), ("maps", None), ("grasps", (1, 2))],
                         ids=["grasps", "maps", "grasps-part"])
def test_rerunning_a_data_job_into_its_dataset_fails_at_once_naming_resume(tmp_path, monkeypatch, capsys, job,
                                                                           part):
  from msmem_jax import cli  # pylint: disable=import-outside-toplevel

  out = _dataset(tmp_path / "data", part)
  _no_scene_work(monkeypatch)
  argv = ["generate", job, "--out", out, "--preset", "tiny", "--no-progress"]
  if part is not None:
    argv += ["--process-index", str(part[0]), "--process-count", str(part[1])]
  assert cli.main(argv) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith(f"msmem generate {job}: error: --out {out} already holds a dataset")
  assert "pass --resume" in err[0] and "choose another --out" in err[0] and "resume=True" not in err[0]
  proc, last = cli_probe.probe(argv)  # a fresh process: refused before JAX (let alone a compile) loaded
  assert last == "PROBE 2 []" and "--resume" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_a_part_writer_is_not_stopped_by_another_parts_manifest(tmp_path, monkeypatch, capsys):
  from msmem_jax import cli  # pylint: disable=import-outside-toplevel

  out = _dataset(tmp_path / "data", (1, 2))
  _no_scene_work(monkeypatch)  # part 0 passes the check and starts its job: the forbidden generation
  with pytest.raises(AssertionError, match="scene generation ran"):
    cli.main(["generate", "grasps", "--out", out, "--preset", "tiny", "--process-index", "0", "--process-count", "2"])
  assert capsys.readouterr().err == ""


def test_a_dataset_that_appears_after_the_check_is_still_refused_naming_resume(tmp_path, monkeypatch, capsys):
  """Another writer finishes between the command's early check and the library's check under the lock: the
  library's refusal (worded for Python callers) still reaches the user as the --resume line."""
  from msmem_jax import cli  # pylint: disable=import-outside-toplevel
  from msmem_jax.data import generate_cli, grasp_data  # pylint: disable=import-outside-toplevel

  out = _dataset(tmp_path / "data")
  monkeypatch.setattr(generate_cli, "_refuse_existing", lambda *args: None)  # the early check saw no dataset
  for name in ("build_resources", "make_shard"):
    monkeypatch.setattr(grasp_data, name, lambda *a, **k: pytest.fail("scene generation ran"))
  assert cli.main(["generate", "grasps", "--out", out, "--preset", "tiny", "--no-progress"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "pass --resume" in err[0] and "resume=True" not in err[0]


def test_a_data_job_beside_a_running_writer_fails_in_one_line(tmp_path, monkeypatch, capsys):
  import fcntl  # pylint: disable=import-outside-toplevel

  from msmem_jax import cli  # pylint: disable=import-outside-toplevel
  from msmem_jax.data import grasp_data  # pylint: disable=import-outside-toplevel

  out = tmp_path / "data"
  out.mkdir()
  for name in ("build_resources", "make_shard"):
    monkeypatch.setattr(grasp_data, name, lambda *a, **k: pytest.fail("scene generation ran"))
  with open(out / ".lock", "a+") as lock:  # another writer holds the dataset
    fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    assert cli.main(["generate", "grasps", "--out", str(out), "--preset", "tiny", "--no-progress"]) == 1
  err = capsys.readouterr().err.strip().splitlines()
  assert err == [f"msmem generate grasps: error: another process is writing {out} (its lock is held); wait for it "
                 f"to end, or choose another --out"]


def test_evaluate_table1_refuses_bad_input_before_loading_jax(tmp_path):
  """Unknown policies, a missing FE-vMF checkpoint and an --out that holds another run's episodes (without
  --resume) end in one line and exit status 2, before anything heavy is imported; the CLI's policy list is the
  library's."""
  base = ["evaluate", "table1", "--preset", "tiny", "--json", str(tmp_path / "t.json"), "--out", str(tmp_path / "o")]
  cases = [(["--policies", "ms-mem,spiral"], "spiral"),
           (["--proposer", "fevmf", "--proposer-checkpoint", str(tmp_path / "none")], "msmem train fevmf")]
  (tmp_path / "o").mkdir()
  (tmp_path / "o" / "episodes.jsonl").write_text('{"policy": "ms-mem"}\n')
  cases.append(([], "--resume"))
  for extra, word in cases:
    proc, last = cli_probe.probe(base + extra)
    assert last == "PROBE 2 []", (extra, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("msmem evaluate table1: error:") and word in lines[0], lines
  from msmem_jax import cli  # pylint: disable=import-outside-toplevel
  from msmem_jax.eval.episodes import POLICIES  # pylint: disable=import-outside-toplevel
  assert sorted(POLICIES) == sorted(cli.TABLE1_POLICIES)
