"""The object-level σ_p (`msmem_jax.models.object_push`) and its training (`msmem_jax.train.object_push`,
``msmem train push-objects``).

Against independent references: the component labelling against `scipy.ndimage.label`; a rigid move by whole cells
against the geometric rule (which moves the touched object the same way) and a quarter turn against numpy's
``rot90``; the pair relations against a loop; the training targets against hand-computed motions; the mirror
augmentation against the features of the mirrored scene. Training: the loss falls, a checkpoint loads as the trained
network (and through the evaluation's loader), a stopped run resumes to an uninterrupted one's parameters, a corrupt
checkpoint is an error; the command line's refusals. Synthetic data (`FakePushes`: two boxes, the first pushed into
the second along +y) on the tiny grid.
"""

import dataclasses
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from scipy import ndimage

from msmem_jax import cli
from msmem_jax.belief import Belief, expected_occupancy
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.models import object_push as OP
from msmem_jax.planner.predictors import GeometricPredictor, GeometricPredictorConfig, footprint
from msmem_jax.train import checkpoint as ckpt
from msmem_jax.train import object_push as T

GRID = GridSpec.preset("tiny")  # 40 × 20 × 13, 2 cm
C = 4
CFG = OP.ObjectPushConfig(max_components=6, label_iterations=30, width=16, depth=1, heads=2, n_classes=C)


def _belief(occupied: np.ndarray, classes: np.ndarray, seen: float = 1.0, seed: int = 0) -> Belief:
  """A belief that knows ``occupied`` (nx, ny, nz) on a fraction ``seen`` of its columns (the rest at the prior)."""
  rng = np.random.default_rng(seed)
  mask = rng.uniform(size=occupied.shape[:2]) < seen
  occ = np.stack([1 + 9 * (occupied & mask[..., None]), 1 + 9 * (~occupied & mask[..., None])], -1)
  sem = 1 + 9 * (np.eye(C)[classes] * mask[..., None])
  return Belief(jnp.asarray(occ, jnp.float32), jnp.asarray(sem, jnp.float32))


def _xy(i, j, grid=GRID):
  return (np.array([i, j], np.float64) + 0.5) * grid.voxel_size + np.asarray(grid.origin[:2])


# ------------------------------------------------------------------------------------------------------- labels
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_label_components_match_scipy(seed):
  rng = np.random.default_rng(seed)
  foot = ndimage.binary_opening(rng.uniform(size=GRID.shape2d) < 0.45)
  ref, n = ndimage.label(foot)  # 4-connectivity by default
  sizes = np.bincount(ref.ravel())[1:]
  k = 5
  comps = OP.label_components(jnp.asarray(foot), k, 200, GRID)
  slots = np.asarray(comps.slots)
  assert (slots == k).sum() == (~foot).sum() + sizes[np.argsort(-sizes, kind="stable")][k:].sum()
  areas = np.asarray(comps.area)
  assert np.all(np.diff(areas[np.asarray(comps.mask)]) <= 0)  # largest first
  for s in range(min(k, n)):
    cells = slots == s
    labels = np.unique(ref[cells])
    assert len(labels) == 1 and labels[0] > 0  # one scipy component ...
    assert np.array_equal(cells, ref == labels[0])  # ... entirely
    assert areas[s] == cells.sum()
    np.testing.assert_allclose(np.asarray(comps.centroid[s]),
                               np.mean(np.asarray(GRID.cell_centers_2d())[cells], 0), atol=1e-5)
  assert np.asarray(comps.mask).sum() == min(k, n)


def test_label_components_split_when_iterations_are_short():
  foot = np.zeros(GRID.shape2d, bool)
  foot[2:30, 5] = True  # a bar 28 cells long
  comps = OP.label_components(jnp.asarray(foot), 4, 5, GRID)
  assert np.asarray(comps.mask).sum() > 1
  comps = OP.label_components(jnp.asarray(foot), 4, 40, GRID)
  assert np.asarray(comps.mask).sum() == 1


def test_pair_relations_against_a_loop():
  rng = np.random.default_rng(3)
  tok = rng.normal(size=(5, CFG.num_features)).astype(np.float32)
  tok[:, 1], tok[:, 2] = np.minimum(tok[:, 1], tok[:, 2]), np.maximum(tok[:, 1], tok[:, 2])
  tok[:, 4], tok[:, 5] = np.minimum(tok[:, 4], tok[:, 5]), np.maximum(tok[:, 4], tok[:, 5])
  rel = np.asarray(OP.pair_relations(jnp.asarray(tok)))
  for i in range(5):
    for j in range(5):
      ga = max(tok[j, 1] - tok[i, 2], tok[i, 1] - tok[j, 2])
      gb = max(tok[j, 4] - tok[i, 5], tok[i, 4] - tok[j, 5])
      want = [tok[j, 0] - tok[i, 0], tok[j, 3] - tok[i, 3], ga, gb, tok[j, 1] - tok[i, 2], min(ga, gb)]
      np.testing.assert_allclose(rel[i, j], want, rtol=1e-6, atol=1e-6)


# ------------------------------------------------------------------------------------------------------- update
def _two_boxes():
  nx, ny, nz = GRID.shape
  occ = np.zeros((nx, ny, nz), bool)
  occ[10:15, 4:8, :5] = True  # A: pushed along +y
  occ[25:29, 10:14, :4] = True  # B: elsewhere
  cls = np.zeros((nx, ny), np.int64)
  cls[10:15, 4:8] = 1
  cls[25:29, 10:14] = 2
  return occ, cls


def test_whole_cell_move_equals_the_rule():
  """Moving the touched object by the rule's shift (and nothing else) is the rule without its disturbance."""
  occ, cls = _two_boxes()
  belief = _belief(occ, cls)
  start, end = _xy(12, 1), _xy(12, 7)  # contact at cell row 4: the rule shifts A by 3 cells along +y
  swept = np.zeros(GRID.shape, bool)
  swept[11:14, 1:8, :2] = True
  rule = GeometricPredictor(GeometricPredictorConfig(disturb=False))
  want = rule.push(None, belief, start, end, jnp.asarray(swept), GRID)
  foot = footprint(belief, rule.config)
  comps = OP.label_components(foot, 4, 30, GRID)
  ci, cj, s, hit = OP.first_contact(foot, start, end, GRID, rule.config.segment_samples)
  assert bool(hit) and (int(ci), int(cj)) == (12, 4)
  contact = start + float(s) * (end - start)
  shift = round((end[1] - contact[1]) / GRID.voxel_size)  # the rule's shift, in cells
  assert shift == 3
  slot = int(np.asarray(comps.slots)[12, 5])
  moving = np.arange(4) == slot
  motion = np.zeros((4, 3), np.float32)
  motion[slot, 0] = shift * GRID.voxel_size  # along u = +y
  got = OP.apply_motions(belief, comps, jnp.asarray(moving), jnp.asarray(motion), start, end, jnp.asarray(swept),
                         GRID, rule.config)
  np.testing.assert_array_equal(np.asarray(got.occupancy), np.asarray(want.occupancy))
  np.testing.assert_array_equal(np.asarray(got.semantic), np.asarray(want.semantic))


def test_quarter_turn_against_an_index_rotation():
  """A five-cell Z whose centroid is a cell centre: a quarter turn about it permutes cells exactly."""
  nx, ny, nz = GRID.shape
  cells = [(15, 8), (16, 8), (17, 8), (17, 9), (15, 7)]  # centroid (16, 8)
  occ = np.zeros((nx, ny, nz), bool)
  for i, j in cells:
    occ[i, j, :3] = True
  cls = np.where(occ.any(-1), 3, 0)
  belief = _belief(occ, cls)
  comps = OP.label_components(jnp.asarray(occ.any(-1)), 2, 30, GRID)
  np.testing.assert_allclose(np.asarray(comps.centroid[0]), _xy(16, 8), atol=1e-6)
  start, end = _xy(30, 2), _xy(30, 4)  # a push elsewhere (u = +y); only the motion matters here
  motion = jnp.asarray([[0.0, 0.0, math.pi / 2], [0.0, 0.0, 0.0]], jnp.float32)
  got = OP.apply_motions(belief, comps, jnp.asarray([True, False]), motion, start, end,
                         jnp.zeros(GRID.shape, bool), GRID, GeometricPredictorConfig())
  got_occ = np.asarray(expected_occupancy(got)) > 0.5
  ref = np.zeros_like(occ)
  for i, j in cells:  # +90° about z in index space about (16, 8): (i, j) → (16 − (j − 8), 8 + (i − 16))
    ref[16 - (j - 8), 8 + (i - 16), :3] = True
  assert not np.array_equal(ref, occ)  # the Z is not symmetric under the turn
  np.testing.assert_array_equal(got_occ, ref)
  sem = np.asarray(got.semantic)
  for i, j in np.argwhere(ref.any(-1)):
    assert np.argmax(sem[i, j]) == 3  # the cells it lands on carry its class
  left = occ & ~ref  # the cells it left are known free
  assert left.any() and np.all(np.asarray(expected_occupancy(got))[left] < 0.5)


# ------------------------------------------------------------------------------------------------------- targets
def _scene(shift_a: float, shift_b: float, turn_b: float = 0.0):
  """Two boxes' poses before and after: A moves ``shift_a`` m and B ``shift_b`` m along +y, B turns ``turn_b``."""
  pos0 = np.zeros((3, 3), np.float32)
  pos0[0, :2] = _xy(12, 5.5)
  pos0[1, :2] = _xy(26.5, 11.5)
  pos1 = pos0.copy()
  pos1[0, 1] += shift_a
  pos1[1, 1] += shift_b
  quat0 = np.tile(np.array([1, 0, 0, 0], np.float32), (3, 1))
  quat1 = quat0.copy()
  quat1[1] = [math.cos(turn_b / 2), 0, 0, math.sin(turn_b / 2)]
  return dict(scene_pos=pos0, after_pos=pos1, scene_quat=quat0, after_quat=quat1,
              scene_valid=np.array([True, True, False]))


def test_motion_targets_hand_computed():
  occ, cls = _two_boxes()
  belief = _belief(occ, cls)
  comps = OP.label_components(occ.any(-1), 4, 30, GRID)
  start, end = _xy(12, 1), _xy(12, 7)  # u = +y, v = -x
  turn = 0.3
  motion, moved, matched = OP.motion_targets(comps, _scene(0.04, 0.005, turn), start, end, GRID, CFG)
  sa, sb = int(np.asarray(comps.slots)[12, 5]), int(np.asarray(comps.slots)[26, 11])
  assert matched[sa] and matched[sb] and matched.sum() == 2
  np.testing.assert_allclose(motion[sa], [0.04, 0.0, 0.0], atol=1e-6)
  assert moved[sa]
  # B's centroid is its centre: it moves with the centre (0.005 m along +y) and turns
  cb = np.asarray(comps.centroid[sb], np.float64)
  p0 = _xy(26.5, 11.5)
  rot = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
  d = p0 + np.array([0.0, 0.005]) + rot @ (cb - p0) - cb
  np.testing.assert_allclose(motion[sb], [d[1], -d[0], turn], atol=1e-5)
  assert moved[sb]  # 0.005 m is below move_epsilon, but the turn is above turn_epsilon
  motion, moved, _ = OP.motion_targets(comps, _scene(0.04, 0.005), start, end, GRID, CFG)
  assert not moved[sb]


def test_unmatched_objects_do_not_count():
  occ, cls = _two_boxes()
  comps = OP.label_components(occ.any(-1), 4, 30, GRID)
  scene = _scene(0.04, 0.0)
  scene["scene_valid"] = np.array([True, False, False])  # B's object is not in the scene record
  _, _, matched = OP.motion_targets(comps, scene, _xy(12, 1), _xy(12, 7), GRID, CFG)
  assert matched[int(np.asarray(comps.slots)[12, 5])] and matched.sum() == 1


# ------------------------------------------------------------------------------------------------------- data
def _push_example(i: int, seen: float = 0.85) -> dict:
  """Box A pushed along +y by 3-5 cells into box B, which moves on by the rest; partly seen."""
  rng = np.random.default_rng(50 + i)
  nx, ny, nz = GRID.shape
  xa = int(rng.integers(6, 28))
  a_shift, b_shift = int(rng.integers(3, 6)), int(rng.integers(0, 3))
  occ = np.zeros((nx, ny, nz), bool)
  occ[xa:xa + 4, 4:8, :5] = True
  occ[xa:xa + 4, 9:12, :4] = True
  cls = np.zeros((nx, ny), np.int64)
  cls[xa:xa + 4, 4:8] = 1
  cls[xa:xa + 4, 9:12] = 2
  after = np.zeros_like(occ)
  after[xa:xa + 4, 4 + a_shift:8 + a_shift, :5] = True
  after[xa:xa + 4, 9 + b_shift:12 + b_shift, :4] = True
  b = _belief(occ, cls, seen=seen, seed=i)
  pos0 = np.zeros((3, 3), np.float32)
  pos0[0, :2], pos0[1, :2] = _xy(xa + 1.5, 5.5), _xy(xa + 1.5, 10)
  pos1 = pos0.copy()
  pos1[0, 1] += a_shift * GRID.voxel_size
  pos1[1, 1] += b_shift * GRID.voxel_size
  quat = np.tile(np.array([1, 0, 0, 0], np.float32), (3, 1))
  swept = np.zeros((nx, ny, nz), bool)
  swept[xa + 1:xa + 3, 1:4 + a_shift, :2] = True
  return dict(occupancy=np.asarray(b.occupancy), semantic=np.asarray(b.semantic), swept=swept,
              start_xy=_xy(xa + 1.5, 1).astype(np.float32), end_xy=_xy(xa + 1.5, 4 + a_shift).astype(np.float32),
              scene_pos=pos0, after_pos=pos1, scene_quat=quat, after_quat=quat.copy(),
              scene_valid=np.array([True, True, False]), gt_occupancy_before=occ, gt_occupancy_after=after,
              scene_index=np.int64(i))


class FakePushes:
  """A push dataset with `msmem_jax.data.action_data.ActionDataset`'s interface."""

  def __init__(self, n: int = 12, seen: float = 0.85):
    self.config = {"data": {"skill": "push", "grid": GRID.to_dict()}}
    self.seed = 5
    self._examples = [_push_example(i, seen) for i in range(n)]

  def __len__(self):
    return len(self._examples)

  def example(self, i, keys=None):
    e = self._examples[int(i)]
    return {k: e[k] for k in (keys if keys is not None else e)}


def test_mirrored_example_has_mirrored_features_and_targets():
  ds = FakePushes(2, seen=1.0)  # fully seen: each box one component
  cfg = dataclasses.replace(CFG, max_components=4)
  arrays = T.build_arrays(ds, [0], GRID, cfg, mirror=True)
  orig, mirr = ({k: v[n] for k, v in arrays.items()} for n in (0, 1))
  assert orig["mask"].sum() == mirr["mask"].sum() == 2
  # the same objects in the same order (equal areas break ties by label, which the mirror may swap: sort by area, a)
  def order(a):
    m = np.flatnonzero(a["mask"])
    return m[np.lexsort((a["tokens"][m, 0], a["tokens"][m, 6]))]

  io, im = order(orig), order(mirr)
  to, tm = orig["tokens"][io], mirr["tokens"][im]
  np.testing.assert_allclose(tm[:, 0], to[:, 0], atol=1e-5)  # along the push: unchanged
  np.testing.assert_allclose(tm[:, 3], -to[:, 3], atol=1e-5)  # across it: mirrored
  np.testing.assert_allclose(orig["motion"][io][:, 0], mirr["motion"][im][:, 0], atol=1e-6)
  np.testing.assert_allclose(orig["motion"][io][:, 1], -mirr["motion"][im][:, 1], atol=1e-6)
  np.testing.assert_array_equal(orig["moved"][io], mirr["moved"][im])


def _train_config(**kw):
  train = dict(total_steps=30, warmup_steps=2, eval_every=10, log_every=5, checkpoint_every=10, batch_size=4,
               learning_rate=3e-3, progress=False)
  train.update(kw)
  return T.ObjectPushTrainConfig.preset("cpu", network=dict(max_components=6, label_iterations=30, width=16, depth=1,
                                                            heads=2), **train)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  out = str(tmp_path_factory.mktemp("objects") / "run")
  result = T.train_object_push(FakePushes(), out, _train_config(), val_fraction=0.25)
  return out, result


def test_training_loss_falls(trained):
  _, result = trained
  losses = [r["loss"] for r in result.rows if r.get("loss") is not None]
  assert len(losses) >= 4 and np.mean(losses[-2:]) < 0.7 * np.mean(losses[:2])


def test_checkpoint_round_trip_and_evaluation_loader(trained):
  out, result = trained
  net = OP.load_object_push(out)
  assert net.config.n_classes == C and net.config.width == 16
  graphdef, params = nnx.split(net, nnx.Param)
  for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(result.state.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  from msmem_jax.eval import predictors as P

  module, record = P._load_action_module("push", out, GRID)  # noqa: SLF001 (the loader the evaluation uses)
  assert isinstance(module, OP.ObjectPushNet) and record["sha256"]
  ex = FakePushes(1).example(0)
  b = Belief(jnp.asarray(ex["occupancy"]), jnp.asarray(ex["semantic"]))
  from msmem_jax.models.seam import nnx_predictor

  pred, p = nnx_predictor(module)
  fn = jax.jit(lambda p, b, s, e, w: pred.push(p, b, s, e, w, GRID))
  got = fn(p, b, ex["start_xy"], ex["end_xy"], jnp.asarray(ex["swept"]))
  want = module.push(b, ex["start_xy"], ex["end_xy"], jnp.asarray(ex["swept"]), GRID)
  np.testing.assert_allclose(np.asarray(got.occupancy), np.asarray(want.occupancy), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="classes"):
    module.push(Belief(b.occupancy, b.semantic[..., :2]), ex["start_xy"], ex["end_xy"], jnp.asarray(ex["swept"]), GRID)


def test_push_is_vmappable_over_candidates(trained):
  out, _ = trained
  net = OP.load_object_push(out)
  graphdef, state = nnx.split(net)
  ds = FakePushes(3)
  ex = [ds.example(i) for i in range(3)]
  b = Belief(jnp.asarray(ex[0]["occupancy"]), jnp.asarray(ex[0]["semantic"]))
  starts = jnp.stack([e["start_xy"] for e in ex])
  ends = jnp.stack([e["end_xy"] for e in ex])
  swept = jnp.stack([e["swept"] for e in ex])
  one = jax.jit(lambda st, s, e, w: nnx.merge(graphdef, st).push(b, s, e, w, GRID))
  many = jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))(state, starts, ends, swept)
  for k in range(3):
    np.testing.assert_allclose(np.asarray(many.occupancy[k]), np.asarray(one(state, starts[k], ends[k], swept[k]).occupancy),
                               rtol=1e-5, atol=1e-5)


def test_resume_equals_an_uninterrupted_run(tmp_path):
  full = T.train_object_push(FakePushes(), str(tmp_path / "full"), _train_config(total_steps=20), val_fraction=0.25)
  T.train_object_push(FakePushes(), str(tmp_path / "cut"), _train_config(total_steps=20), val_fraction=0.25,
                      steps=10)
  resumed = T.train_object_push(FakePushes(), str(tmp_path / "cut"), _train_config(total_steps=20),
                                val_fraction=0.25, resume=True)
  assert resumed.state.step == full.state.step == 20
  for a, b in zip(jax.tree.leaves(full.state.params), jax.tree.leaves(resumed.state.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  with pytest.raises(ValueError, match="holds"):
    T.train_object_push(FakePushes(), str(tmp_path / "full"), _train_config(total_steps=20), val_fraction=0.25)


def test_corrupt_checkpoint_is_an_error(trained, tmp_path):
  out, _ = trained
  step = ckpt.latest(os.path.join(out, "checkpoints"))
  bad = tmp_path / "bad"
  import shutil

  shutil.copytree(step, bad)
  files = [os.path.join(r, f) for r, _, fs in os.walk(bad / "state") for f in fs]
  biggest = max(files, key=os.path.getsize)
  with open(biggest, "r+b") as f:
    f.seek(os.path.getsize(biggest) // 2)
    f.write(b"\x00" * 64)
  with pytest.raises(ValueError):
    OP.load_object_push(str(bad))
  cfg = json.loads((bad / "config.json").read_text())
  cfg["model"] = "something else"
  (bad / "config.json").write_text(json.dumps(cfg))
  with pytest.raises(ValueError, match="not an object_push checkpoint"):
    OP.load_object_push(str(bad))


def test_grasp_data_and_bad_config_are_refused(tmp_path):
  ds = FakePushes(4)
  ds.config = {"data": {"skill": "grasp", "grid": GRID.to_dict()}}
  with pytest.raises(ValueError, match="not push"):
    T.train_object_push(ds, str(tmp_path / "g"), _train_config())
  with pytest.raises(ValueError, match="mixer"):
    OP.ObjectPushConfig(mixer="convolution")
  with pytest.raises(ValueError, match="multiple of heads"):
    OP.ObjectPushConfig(width=10, heads=4)
  with pytest.raises(ValueError, match="unknown"):
    T.ObjectPushTrainConfig.preset("cpu", no_such_field=1)


def test_interaction_mixer_trains(tmp_path):
  cfg = dataclasses.replace(_train_config(total_steps=10), network=dict(max_components=6, label_iterations=30, width=16,
                                                                         depth=1, heads=2, mixer="interaction"))
  result = T.train_object_push(FakePushes(), str(tmp_path / "i"), cfg, val_fraction=0.25)
  assert result.state.step == 10 and np.isfinite([r["loss"] for r in result.rows if r.get("loss") is not None]).all()


def test_cli_refusals(tmp_path, capsys):
  assert cli.main(["train", "push-objects", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
  assert "no dataset at --data" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    cli.main(["train", "push-objects", "--out", str(tmp_path / "o")])


def test_loss_against_numpy():
  rng = np.random.default_rng(4)
  k = 5
  cfg = dataclasses.replace(CFG, max_components=k)
  net = OP.ObjectPushNet(cfg, rngs=nnx.Rngs(0))
  batch = dict(tokens=rng.normal(size=(3, k, cfg.num_features)).astype(np.float32),
               mask=rng.uniform(size=(3, k)) < 0.8, motion=rng.normal(scale=0.05, size=(3, k, 3)).astype(np.float32),
               moved=rng.uniform(size=(3, k)) < 0.5, matched=rng.uniform(size=(3, k)) < 0.8)
  loss_cfg = T.LossConfig(motion_weight=0.7, huber_cm=1.5, turn_unit=0.2)
  total, metrics = T.object_push_loss(net, {n: jnp.asarray(v) for n, v in batch.items()}, loss_cfg)
  out = np.asarray(net(jnp.asarray(batch["tokens"]), jnp.asarray(batch["mask"])), np.float64)
  matched = batch["matched"] & batch["mask"]
  moved = batch["moved"] & matched
  y = batch["moved"].astype(np.float64)
  z = out[..., 0]
  bce = np.maximum(z, 0) - z * y + np.log1p(np.exp(-np.abs(z)))

  def huber(e, d):
    a = np.abs(e)
    return np.where(a <= d, 0.5 * e ** 2, d * (a - 0.5 * d))

  err = (out[..., 1:3] - batch["motion"][..., :2]) * 100
  turn = (out[..., 3] - batch["motion"][..., 2]) / 0.2
  hub = (huber(err, 1.5).sum(-1) + huber(turn, 1.0)) / 3
  want = bce[matched].mean() + 0.7 * hub[moved].mean()
  np.testing.assert_allclose(float(total), want, rtol=1e-5)
  np.testing.assert_allclose(float(metrics["displacement_cm"]), np.linalg.norm(err, axis=-1)[moved].mean(), rtol=1e-5)
  np.testing.assert_allclose(float(metrics["move_accuracy"]), ((z > 0) == batch["moved"])[matched].mean(), rtol=1e-6)


def test_export_writes_the_weights_and_how_they_were_made(trained, tmp_path):
  from msmem_jax.train import export  # pylint: disable=import-outside-toplevel

  run, result = trained
  out = tmp_path / "sigma_p_x"
  export.export_checkpoint(run, str(out))
  net = OP.load_object_push(str(out))
  for a, b in zip(jax.tree.leaves(nnx.state(net, nnx.Param)), jax.tree.leaves(result.state.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  text = (out / "TRAINING.md").read_text()
  assert "training pushes" in text and "Steps: 30" in text
  record = json.loads((out / "training.json").read_text())
  assert record["model"]["model"] == OP.CHECKPOINT_MODEL and record["step"] == 30


def test_add_vacated_against_numpy():
  rng = np.random.default_rng(7)
  shape = GRID.shape
  def rand_belief():
    occ = rng.uniform(0.5, 5.0, size=shape + (2,)).astype(np.float32)
    return Belief(jnp.asarray(occ), jnp.asarray(rng.uniform(0.5, 5.0, size=shape[:2] + (C,)).astype(np.float32)))

  before, objects, voxels = rand_belief(), rand_belief(), rand_belief()
  got = OP.add_vacated(before, objects, voxels)
  e = [np.asarray(b.occupancy[..., 0] / b.occupancy.sum(-1)) > 0.5 for b in (before, objects, voxels)]
  take = e[0] & e[1] & ~e[2]
  assert 0 < take.sum() < take.size
  want = np.where(take[..., None], np.asarray(voxels.occupancy), np.asarray(objects.occupancy))
  np.testing.assert_array_equal(np.asarray(got.occupancy), want)
  np.testing.assert_array_equal(np.asarray(got.semantic), np.asarray(objects.semantic))


def test_with_vacate_combines_the_two_networks_and_exports(trained, tmp_path):
  from msmem_jax.models import action  # pylint: disable=import-outside-toplevel
  from msmem_jax.models.cnabu import CNABUConfig  # pylint: disable=import-outside-toplevel
  from msmem_jax.train import export  # pylint: disable=import-outside-toplevel

  run, _ = trained
  net = OP.load_object_push(run)
  obs = CNABUConfig.preset("tiny", grid=GRID, n_classes=C, widths=(8, 16), semantic_head="shared")
  cnn = action.ActionCNABU(action.ActionCNABUConfig(skill="push", observation=obs), rngs=nnx.Rngs(2))
  combined = OP.with_vacate(net, cnn)
  assert combined.config.vacate == cnn.config and net.config.vacate is None
  ex = FakePushes(1).example(0)
  b = Belief(jnp.asarray(ex["occupancy"]), jnp.asarray(ex["semantic"]))
  args = (ex["start_xy"], ex["end_xy"], jnp.asarray(ex["swept"]), GRID)
  want = OP.add_vacated(b, net.push(b, *args), cnn.push(b, *args))
  got = combined.push(b, *args)
  np.testing.assert_allclose(np.asarray(got.occupancy), np.asarray(want.occupancy), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="already"):
    OP.with_vacate(combined, cnn)
  # the export with --vacate-from ships both networks; the loader rebuilds the combination
  cnn_dir = str(tmp_path / "cnn" / "checkpoints")
  ckpt.save(cnn_dir, 3, {"params": nnx.state(cnn, nnx.Param)},
            dict(model=action.CHECKPOINT_MODEL, action=cnn.config.to_dict(), grid=GRID.to_dict()))
  out = tmp_path / "sigma_p_v"
  export.export_checkpoint(run, str(out), vacate_from=cnn_dir)
  loaded = OP.load_object_push(str(out))
  assert loaded.config.vacate == cnn.config
  np.testing.assert_allclose(np.asarray(loaded.push(b, *args).occupancy), np.asarray(got.occupancy), rtol=1e-5,
                             atol=1e-5)
  assert "Vacated voxels" in (out / "TRAINING.md").read_text()
  with pytest.raises(ValueError, match="object-level"):
    export.export_checkpoint(cnn_dir, str(tmp_path / "bad"), vacate_from=cnn_dir)
