r"""Export a trained network for shipping: the weights alone, with the model's config and a record of the training.

A training checkpoint (`loop.fit`) holds the weights, the optimiser state, keys and counters. `export_checkpoint`
writes a new checkpoint folder with only ``{"params": ...}`` (about a third of the bytes for Adam) and the same
``config.json``, so the loaders (`models.cnabu.LearnedPredictor.load`, ``msmem evaluate mapping --checkpoint``) read
it like any other, and beside it ``TRAINING.md`` and ``training.json``: the commands that made the run, its data,
steps, wall time, samples/s and the last metrics (from the run's ``config.json`` and ``metrics.jsonl``). The
shipped σ_o checkpoint (``msmem_jax/models/checkpoints/sigma_o_small``) is made this way:
``msmem train export --run RUN --out msmem_jax/models/checkpoints/sigma_o_small``.

The exported folder holds one ``step_XXXXXXXX`` checkpoint (an existing export there is replaced atomically by
the checkpoint writer) and is refused when larger than ``max_bytes`` (default 16 MB, the repository's limit).
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
from typing import Any

import numpy as np
from flax import nnx

from msmem_jax.models import action, cnabu, fevmf, object_push
from msmem_jax.train import checkpoint as ckpt
from msmem_jax.train.loop import METRICS_NAME, find_checkpoint, read_metrics, run_folder

__all__ = ["MAX_BYTES", "TRAINING_JSON", "TRAINING_MD", "export_checkpoint", "training_record"]

MAX_BYTES = 16 * 1024 * 1024
TRAINING_JSON = "training.json"
TRAINING_MD = "TRAINING.md"
_RUN_CONFIG = "config.json"


def _display(path: str) -> str:
  """``path`` relative to the working folder when it lies inside it (records that travel with a repository),
  else absolute."""
  full = os.path.abspath(path)
  rel = os.path.relpath(full)
  return full if rel.startswith("..") else rel


def training_record(run_dir: str, step_folder: str) -> dict[str, Any]:
  """What the run that made ``step_folder`` was: its commands, data, model and training configs (the run's
  ``config.json``), the checkpoint's step, the wall time up to it, the median samples/s, the last training and
  validation metrics up to it, and the software of the checkpoint's manifest."""
  run_cfg = {}
  path = os.path.join(run_dir, _RUN_CONFIG)
  if os.path.exists(path):
    with open(path, encoding="utf-8") as f:
      run_cfg = json.load(f)
  manifest = ckpt.read_manifest(step_folder)
  step = int(manifest["step"])
  rows = [r for r in read_metrics(os.path.join(run_dir, METRICS_NAME)) if int(r["step"]) <= step]
  train_rows = [r for r in rows if r.get("loss") is not None]
  val_rows = [r for r in rows if r.get("val_loss") is not None]
  speed = [r["samples_per_s"] for r in train_rows[1:] if r.get("samples_per_s")]
  last = train_rows[-1] if train_rows else {}
  last_val = val_rows[-1] if val_rows else {}
  data = dict(run_cfg.get("data") or {})
  folder = data.get("folder")
  man_path = os.path.join(folder, "manifest.json") if folder else None
  if man_path and os.path.isfile(man_path):  # the data job's identity: its seed, config and hash
    with open(man_path, encoding="utf-8") as f:
      man = json.load(f)
    job = (man.get("config") or {}).get("data") or {}
    data.update(config_hash=man.get("config_hash"), created=man.get("created"), dataset=man.get("name"), job=dict(
        preset=(man.get("config") or {}).get("preset"), num_scenes=job.get("num_scenes"),
        num_views=job.get("num_views"), vpp_fraction=job.get("vpp_fraction"), depth_dtype=job.get("depth_dtype"),
        seed=man.get("seed"), grid=job.get("grid"), source=job.get("source"), num_points=job.get("num_points"),
        skill=job.get("skill"), num_samples=job.get("num_samples")))
    data["folder"] = _display(folder)
  jobs = []
  for extra in data.get("folders") or []:  # a run on several datasets (msmem train push-objects)
    extra_path = os.path.join(extra, "manifest.json") if extra else None
    if extra_path and os.path.isfile(extra_path):
      with open(extra_path, encoding="utf-8") as f:
        man = json.load(f)
      job = (man.get("config") or {}).get("data") or {}
      jobs.append(dict(command=_data_command(dict(dataset=man.get("name"), folder=_display(extra), job=dict(
          skill=job.get("skill"), preset=(man.get("config") or {}).get("preset"), num_samples=job.get("num_samples"),
          seed=man.get("seed")))), config_hash=man.get("config_hash"), created=man.get("created")))
  if jobs:
    data["jobs"] = jobs
    data["folders"] = [_display(f) for f in data["folders"]]
  return dict(
      step=step, commands=run_cfg.get("commands", []), data=data, model=run_cfg.get("model"),
      observation=run_cfg.get("observation"), training=run_cfg.get("training"), parameters=run_cfg.get("parameters"),
      wall_time_s=float(last["wall_time_s"]) if "wall_time_s" in last else None,
      samples_per_s=float(np.median(speed)) if speed else None,
      last_train={k: v for k, v in last.items() if k.startswith("train_") or k in ("loss", "lr", "grad_norm")},
      last_val={k: v for k, v in last_val.items() if k.startswith("val_")}, val_step=last_val.get("step"),
      versions=manifest.get("versions"), source=_display(step_folder))


def _markdown(rec: dict, command: str) -> str:
  data = rec.get("data") or {}
  lines = [
      "# Shipped checkpoint: how it was made", "",
      f"Exported with `{command}` on {datetime.date.today().isoformat()} from `{rec['source']}` (step {rec['step']}).",
      "", "Training commands of the run:", ""
  ]
  lines += [f"- `{c.get('command')}` ({c.get('time')})" for c in rec.get("commands", [])] or ["- (not recorded)"]
  wall = rec.get("wall_time_s")
  sps = rec.get("samples_per_s")
  kind = (rec.get("model") or {}).get("model")
  if kind == object_push.CHECKPOINT_MODEL:
    data_lines = [f"Data: {data.get('train_examples')} training pushes (each dataset's scenes but the last "
                  f"{data.get('val_fraction')} by scene index, with their x-mirrored copies) and "
                  f"{data.get('val_examples')} validation pushes of `msmem generate actions --skill push`, from these "
                  "data jobs:", ""]
    data_lines += [f"- `{j['command']}` (config hash `{j['config_hash']}`, made {j['created']})"
                   for j in data.get("jobs", [])]
    data_lines.append("")
  else:
    if kind == action.CHECKPOINT_MODEL:
      what = f"`msmem generate actions --skill {(rec.get('model') or {}).get('action', {}).get('skill')}`"
    elif kind == fevmf.CHECKPOINT_MODEL:
      what = f"`msmem generate grasps` ({data.get('points')} belief surface points per scene)"
    else:
      what = f"`msmem generate maps` ({data.get('views_per_scene')} views each)"
    unit = "actions (one per scene; σ_g: the successful grasps)" if kind == action.CHECKPOINT_MODEL else "scenes"
    data_lines = [
        f"Data: {data.get('scenes')} {unit} of {what} (seed {data.get('seed')}; "
        f"{data.get('train_scenes')} for training, the last {data.get('val_scenes')} by scene index for validation).",
        *([f"The data job: `{_data_command(data)}` (config hash `{data.get('config_hash')}`, made "
           f"{data.get('created')})."] if data.get("job") else [])]
  lines += [
      "", *data_lines,
      f"Parameters: {rec.get('parameters')}. Steps: {rec['step']}. Wall time: "
      f"{'n/a' if wall is None else f'{wall:.0f} s ({wall / 3600:.2f} h)'}; median samples/s: "
      f"{'n/a' if sps is None else f'{sps:.3f}'}.", "",
      "The last logged training metrics and the last validation metrics are in `training.json`."
  ]
  vac = rec.get("vacate")
  if vac:
    lines += ["", f"Vacated voxels (`models.object_push.with_vacate`): the per-voxel push CNABU of `{vac['source']}` "
              f"(step {vac['step']}), made by:", ""]
    lines += [f"- `{c.get('command')}` ({c.get('time')})" for c in vac.get("commands", [])] or ["- (not recorded)"]
  cal = rec.get("calibration")
  if cal and "affordance_temperature" in cal:
    lines += [
        "", f"Calibration: affordance Platt scaling, temperature {cal['affordance_temperature']:.4g} and bias "
        f"{cal['affordance_bias']:.4g} on the logit of E[q] (`models.fevmf.calibrate_affordance`), fitted on the "
        f"{cal.get('grasps')} grasps (`msmem evaluate grasps` rules, every E[q] threshold off) executed in the "
        f"training-range scenes {cal['seeds'][0]}..{cal['seeds'][-1]}: pooled 10-bin ECE {cal['ece_after']:.4f} "
        f"(uncalibrated {cal['ece_before']:.4f})."
    ]
  elif cal:
    lines += [
        "", f"Calibration: occupancy temperature T = {cal['temperature']:g} (`models.cnabu.calibrate_occupancy`), "
        f"fitted on the run's {cal.get('scenes')} validation scenes by their mean 10-bin ECE after all views, with "
        f"the calibration applied after every view: {cal['ece']:.4f} (uncalibrated "
        f"{'n/a' if cal.get('uncalibrated_ece') is None else format(cal['uncalibrated_ece'], '.4f')})."
    ]
  return "\n".join(lines) + "\n"


def _data_command(data: dict) -> str:
  job = data["job"]
  if data.get("dataset") == "msmem-actions":
    return (f"msmem generate actions --skill {job.get('skill')} --out {data.get('folder')} --preset "
            f"{job.get('preset')} --samples {job.get('num_samples')} --seed {job.get('seed')}")
  if data.get("dataset") == "msmem_grasp_data":
    return (f"msmem generate grasps --out {data.get('folder')} --preset {job.get('preset') or 'small'} --scenes "
            f"{job.get('num_scenes')} --seed {job.get('seed')}")
  return (f"msmem generate maps --out {data.get('folder')} --preset {job.get('preset')} --scenes {job.get('num_scenes')} "
          f"--views {job.get('num_views')} --seed {job.get('seed')} --vpp-fraction {job.get('vpp_fraction')} "
          f"--depth-dtype {job.get('depth_dtype')}")


def export_checkpoint(run: str | os.PathLike, out: str | os.PathLike, *, step: int | None = None,
                      max_bytes: int = MAX_BYTES, command: str | None = None,
                      calibration: dict | None = None, vacate_from: str | os.PathLike | None = None) -> str:
  """Write the weights of a training run's checkpoint to ``out`` (module docstring); returns the step folder.

  Args:
    run: the training run's folder (``msmem train observation --out``), its ``checkpoints/`` or a step folder.
    out: the export folder (created; a previous export in it is replaced).
    step: the checkpoint step to export (default: the newest).
    max_bytes: refuse an export larger than this many bytes.
    command: the command line recorded in ``TRAINING.md``.
    calibration: a post-hoc calibration to ship with the weights: σ_o's (`train.calibration.fit_occupancy_temperature`'s
      result: its ``temperature`` goes into ``config.json`` as ``calibration.occupancy_temperature``) or FE-vMF's
      (`eval.grasps.calibration_report`'s: ``affordance_temperature`` and ``affordance_bias``); the loaders apply
      it, and the whole record goes into ``training.json``.
    vacate_from: an object-level σ_p run only: a per-voxel push CNABU checkpoint (`models.action`) whose vacated
      voxels join the predictions (`models.object_push.with_vacate`); its weights go into the export, and its
      run's commands into ``TRAINING.md``.

  Raises:
    FileNotFoundError: no checkpoint found.
    ValueError: a corrupt checkpoint (the restore's message), or the export exceeds ``max_bytes``.
  """
  run = os.fspath(run)
  out = os.fspath(out)
  try:
    folder = find_checkpoint(run, step)
  except FileNotFoundError:
    raise FileNotFoundError(f"{run}: no checkpoint{'' if step is None else f' of step {step}'} to export") from None
  run_dir = run_folder(folder)
  config = ckpt.load_config(folder)
  manifest = ckpt.read_manifest(folder)
  ckpt.verify(folder)
  params = ckpt.restore(folder, {"params": _abstract_params(config, folder)}, partial=True,
                        check=False).state["params"]
  step_num = int(manifest["step"])
  vacate_rec = None
  if vacate_from is not None:
    if config.get("model") != object_push.CHECKPOINT_MODEL:
      raise ValueError(f"--vacate-from applies to an object-level sigma_p run (msmem train push-objects), not a "
                       f"{config.get('model')} checkpoint")
    cnn_folder = find_checkpoint(os.fspath(vacate_from))
    combined = object_push.with_vacate(object_push.load_object_push(folder), action.load_action_cnabu(cnn_folder))
    params = nnx.state(combined, nnx.Param)
    config = dict(config, object_push=combined.config.to_dict())
    cnn_rec = training_record(run_folder(cnn_folder), cnn_folder)
    vacate_rec = dict(source=cnn_rec["source"], step=cnn_rec["step"], commands=cnn_rec["commands"])
  os.makedirs(out, exist_ok=True)
  for name in os.listdir(out):  # one checkpoint per export folder
    full = os.path.join(out, name)
    if name.startswith("step_") and os.path.isdir(full):
      shutil.rmtree(full)
  if calibration is not None and "affordance_temperature" in calibration:  # FE-vMF (eval.grasps.calibration_report)
    config = dict(config, calibration=dict(affordance_temperature=float(calibration["affordance_temperature"]),
                                           affordance_bias=float(calibration["affordance_bias"])))
  elif calibration is not None:
    config = dict(config, calibration=dict(occupancy_temperature=float(calibration["temperature"])))
  written = ckpt.save(out, step_num, {"params": params}, config, metadata=dict(exported_from=_display(folder)))
  size = sum(os.path.getsize(os.path.join(r, n)) for r, _, names in os.walk(written) for n in names)
  if size > max_bytes:
    shutil.rmtree(written)
    raise ValueError(f"the export is {size} bytes, over the limit of {max_bytes}")
  rec = training_record(run_dir, folder)
  rec["exported_bytes"] = int(size)
  rec["calibration"] = calibration
  rec["vacate"] = vacate_rec
  command = command or f"msmem train export --run {run} --out {out}"
  with open(os.path.join(out, TRAINING_JSON), "w", encoding="utf-8") as f:
    json.dump(dict(rec, export_command=command), f, indent=2, sort_keys=True)
    f.write("\n")
  with open(os.path.join(out, TRAINING_MD), "w", encoding="utf-8") as f:
    f.write(_markdown(rec, command))
  return written


def _abstract_params(config: dict, folder: str):
  """The abstract ``nnx.Param`` state of the network a checkpoint's ``config.json`` describes."""
  if isinstance(config, dict) and config.get("model") == object_push.CHECKPOINT_MODEL and "object_push" in config:
    spec = object_push.ObjectPushConfig.from_dict(config["object_push"])
    return nnx.split(nnx.eval_shape(lambda: object_push.ObjectPushNet(spec, rngs=nnx.Rngs(0))), nnx.Param)[1]
  if isinstance(config, dict) and config.get("model") == action.CHECKPOINT_MODEL and "action" in config:
    spec = action.ActionCNABUConfig.from_dict(config["action"])
    return nnx.split(nnx.eval_shape(lambda: action.ActionCNABU(spec, rngs=nnx.Rngs(0))), nnx.Param)[1]
  if isinstance(config, dict) and config.get("model") == fevmf.CHECKPOINT_MODEL and "fevmf" in config:
    net = fevmf.FEVMFConfig.from_dict(config["fevmf"])
    return nnx.split(nnx.eval_shape(lambda: fevmf.FEVMF(net, rngs=nnx.Rngs(0))), nnx.Param)[1]
  if not isinstance(config, dict) or config.get("model") != cnabu.CHECKPOINT_MODEL or "cnabu" not in config:
    raise ValueError(f"{os.path.join(folder, ckpt.CONFIG_NAME)}: not a checkpoint of a network this command exports "
                     f"(config.json needs \"model\": \"{cnabu.CHECKPOINT_MODEL}\", \"{fevmf.CHECKPOINT_MODEL}\", "
                     f"\"{action.CHECKPOINT_MODEL}\" or \"{object_push.CHECKPOINT_MODEL}\")")
  spec = cnabu.CNABUConfig.from_dict(config["cnabu"])
  abstract = nnx.eval_shape(lambda: cnabu.ObservationCNABU(spec, rngs=nnx.Rngs(0)))
  return nnx.split(abstract, nnx.Param)[1]
