"""The JAX polytope ray caster against C MuJoCo's `mj_multiRay` / `mj_ray` on the same scenes.

The MuJoCo reference model is built here from the library's vertices (mesh geoms, MuJoCo computes their
convex hull) and half extents (box geoms), plus the shelf boards as static box geoms, so the reference
shares no code with the caster (which uses the half-space form of the same polytopes).
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from msmem_jax.geometry import Intrinsics, ViewPool, camera_rays, look_at, viewpoint_pool
from msmem_jax.sim import render as R
from msmem_jax.sim.library import default_library
from msmem_jax.sim.types import Scene, ShelfSpec

LIB = default_library()
SHELF = ShelfSpec()
FAR = 1.5


# ------------------------------------------------------------------------------------- helpers
def _rand_quat(rng):
  q = rng.normal(size=4)
  return q / np.linalg.norm(q)


def random_scene(seed, n_objects=14, capacity=20, tipped=0.3, library=LIB, shelf=SHELF):
  """Objects upright on the floor (random yaw) or tipped and floating (random rotation); overlaps are
  allowed (the nearest surface is still well defined). One invalid slot sits in plain view."""
  rng = np.random.default_rng(seed)
  lo, hi = np.asarray(shelf.interior_lower), np.asarray(shelf.interior_upper)
  k = library.n_classes - 1
  he = library.half_extents
  cid = np.zeros(capacity, np.int32)
  pos = np.zeros((capacity, 3))
  quat = np.tile([1.0, 0, 0, 0], (capacity, 1))
  valid = np.zeros(capacity, bool)
  for s in rng.choice(capacity, n_objects, replace=False):
    c = int(rng.integers(1, k + 1))
    if rng.random() < tipped:
      q, z = _rand_quat(rng), rng.uniform(0.06, 0.19)
    else:
      a = rng.uniform(0, np.pi)
      q, z = np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)]), lo[2] + he[c, 2]
    cid[s], valid[s], quat[s] = c, True, q
    pos[s] = [rng.uniform(lo[0] + 0.05, hi[0] - 0.05), rng.uniform(lo[1] + 0.05, hi[1] - 0.05), z]
  ghost = int(np.flatnonzero(~valid)[0])
  cid[ghost], pos[ghost] = 5, [0.0, 0.08, 0.12]  # invalid: must never be hit
  return Scene(jnp.asarray(cid), jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32), jnp.asarray(valid))


def mujoco_model(scene, library=LIB, shelf=SHELF):
  """MjModel + MjData of the scene, and the class label of every geom."""
  cid, valid = np.asarray(scene.class_id), np.asarray(scene.valid)
  pos, quat = np.asarray(scene.pos, np.float64), np.asarray(scene.quat, np.float64)
  fmt = lambda a: " ".join(f"{x:.9g}" for x in np.ravel(a))  # noqa: E731
  assets = [f'<mesh name="m{c.class_id}" vertex="{fmt(np.asarray(c.vertices, np.float64))}" maxhullvert="64"/>'
            for c in library.classes if c.kind != "box"]
  lo, hi = shelf.boxes()
  geoms = [f'<geom name="s{b}" type="box" pos="{fmt(0.5 * (lo[b] + hi[b]))}" size="{fmt(0.5 * (hi[b] - lo[b]))}"/>'
           for b in range(len(lo))]
  for i in np.flatnonzero(valid):
    c = library.classes[cid[i] - 1]
    g = (f'<geom name="o{i}" type="box" size="{fmt(np.asarray(c.half_extents, np.float64))}"/>' if c.kind == "box"
         else f'<geom name="o{i}" type="mesh" mesh="m{c.class_id}"/>')
    geoms.append(f'<body name="b{i}" pos="{fmt(pos[i])}" quat="{fmt(quat[i])}">{g}</body>')
  xml = f'<mujoco><asset>{"".join(assets)}</asset><worldbody>{"".join(geoms)}</worldbody></mujoco>'
  m = mujoco.MjModel.from_xml_string(xml)
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)]
  label = np.array([0 if n[0] == "s" else cid[int(n[1:])] for n in names], np.int32)
  # the geom's index in `scene_polytopes` (objects by slot, then the boards)
  index = np.array([len(cid) + int(n[1:]) if n[0] == "s" else int(n[1:]) for n in names], np.int32)
  return m, d, label, index


def assert_ties(polys, origins, dirs, ours_t, ref_index, tol=2e-5):
  """Each ray's distance to the polytope MuJoCo reported (cast against that polytope alone) equals our
  nearest distance: the class mismatch is a tie between two touching surfaces, not a wrong hit."""
  for o, u, t, j in zip(origins, dirs, ours_t, ref_index):
    alone = polys.replace(valid=polys.valid & (jnp.arange(polys.count) == j))
    tj = float(R.cast_rays(alone, jnp.asarray(o, jnp.float32), jnp.asarray(u, jnp.float32)[None]).t[0])
    assert abs(tj - t) < tol, (tj, t, j)


def mj_rays(model, origin, dirs):
  """`mj_multiRay` from one origin: distances (inf: miss), labels (−1: miss), geom ids."""
  m, d, label, _ = model
  n = len(dirs)
  geom, dist = np.zeros(n, np.int32), np.zeros(n)
  mujoco.mj_multiRay(m, d, np.asarray(origin, np.float64), np.ascontiguousarray(dirs, np.float64).ravel(), None, True,
                     -1, geom, dist, None, n, mujoco.mjMAXVAL)
  hit = geom >= 0
  return np.where(hit, dist, np.inf), np.where(hit, label[np.maximum(geom, 0)], -1), geom


def _agreement(depth, cls, ref_depth, ref_cls):
  both_nan = np.isnan(depth) & np.isnan(ref_depth)
  err = np.where(both_nan, 0.0, np.abs(depth - ref_depth))
  err = np.where(np.isnan(err), np.inf, err)
  both = (cls >= 0) & (ref_cls >= 0)
  return err, both & (cls != ref_cls)


# --------------------------------------------------------------------------------- vs MuJoCo
@pytest.fixture(scope="module")
def pool():
  return ViewPool.default(stride=8)


@pytest.mark.parametrize("seed", [0, 1])
def test_pool_views_match_mj_multiray(pool, seed):
  """All 300 default-pool views (80×60 rays each) of a random scene."""
  scene = random_scene(seed)
  depth, cls = jax.jit(lambda s: R.render_views(s, pool, LIB, SHELF, far=FAR))(scene)
  depth, cls = np.asarray(depth).reshape(pool.num_views, -1), np.asarray(cls).reshape(pool.num_views, -1)
  model = mujoco_model(scene)
  polys = R.scene_polytopes(scene, LIB, SHELF)
  errs, n_both, n_hit_obj, n_ties = [], 0, 0, 0
  for v in range(pool.num_views):
    o = np.asarray(pool.poses[v, :3, 3], np.float64)
    dirs = np.asarray(pool.directions[v], np.float64)
    t, lab, geom = mj_rays(model, o, dirs)
    ref = t * np.asarray(pool.depth_factor[v], np.float64)
    ref_cls = np.where(ref <= FAR, lab, -1)
    ref = np.where(ref <= FAR, ref, np.nan)
    err, mism = _agreement(depth[v], cls[v], ref, ref_cls)
    errs.append(err)
    n_both += int(((cls[v] >= 0) & (ref_cls >= 0)).sum())
    n_hit_obj += int((ref_cls > 0).sum())
    r = np.flatnonzero(mism)  # a class mismatch must be a genuine tie between two surfaces
    n_ties += len(r)
    f = np.asarray(pool.depth_factor[v])[r]
    assert_ties(polys, [o] * len(r), dirs[r], depth[v, r] / f, model[3][geom[r]], tol=2e-5)
  err = np.concatenate(errs)
  assert (err <= 1e-4).mean() >= 0.999, f"depth agreement {(err <= 1e-4).mean():.6f}"
  assert np.median(err[np.isfinite(err)]) < 1e-6
  assert n_hit_obj > 0.1 * err.size  # the views really see objects
  assert n_ties <= 1e-4 * n_both, f"{n_ties} class mismatches (ties) of {n_both}"


def test_sampled_scenes_match_the_physics_model(pool):
  """Scenes from `sample_scene`, compiled by `msmem_jax.sim.mjcf.build_model` (the simulator's own
  MJCF: free-joint bodies, mesh hulls): what the caster renders is what MuJoCo simulates."""
  from msmem_jax.sim.mjcf import ModelConfig, build_model  # pylint: disable=import-outside-toplevel
  from msmem_jax.sim.scene import sample_scenes  # pylint: disable=import-outside-toplevel

  scenes = sample_scenes(jax.random.key(3), 2)
  views = pool.subset(range(0, 300, 5))
  render = jax.jit(lambda s: R.render_views(s, views, LIB, SHELF, far=FAR))
  n_px = n_ok = n_mism = 0
  for b in range(2):
    scene = jax.tree.map(lambda x: x[b], scenes)
    m, layout = build_model(scene, LIB, SHELF, ModelConfig(gripper=None))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    label = np.zeros(m.ngeom, np.int32)
    label[layout.geom[layout.geom >= 0]] = np.asarray(scene.class_id)[layout.geom >= 0]
    depth, cls = render(scene)
    for v in range(views.num_views):
      t, lab, _ = mj_rays((m, d, label, None), np.asarray(views.poses[v, :3, 3], np.float64),
                          np.asarray(views.directions[v], np.float64))
      ref = t * np.asarray(views.depth_factor[v], np.float64)
      ref_cls = np.where(ref <= FAR, lab, -1)
      err, mism = _agreement(np.asarray(depth[v]).ravel(), np.asarray(cls[v]).ravel(),
                             np.where(ref <= FAR, ref, np.nan), ref_cls)
      n_px, n_ok, n_mism = n_px + err.size, n_ok + int((err <= 1e-4).sum()), n_mism + int(mism.sum())
  assert n_ok >= 0.999 * n_px
  assert n_mism <= 1e-4 * n_px


def test_random_cameras_and_intrinsics_match_mj_multiray():
  """Random intrinsics (non-centred principal point, non-square pixels) and camera poses: in front of
  the shelf, above it, inside the compartment and looking along the boards."""
  rng = np.random.default_rng(7)
  intr = Intrinsics(fx=71.0, fy=64.5, cx=41.3, cy=27.9, width=90, height=56)
  render = jax.jit(lambda s, p: R.render(s, intr, p, LIB, SHELF, far=FAR))
  polys_of = lambda s: R.scene_polytopes(s, LIB, SHELF)  # noqa: E731
  n_px, n_ok, n_mism, n_both = 0, 0, 0, 0
  for seed in range(3):
    scene = random_scene(100 + seed, n_objects=12, tipped=0.5)
    model = mujoco_model(scene)
    eyes = [rng.uniform([-0.4, -0.5, 0.0], [0.4, -0.15, 0.45]), rng.uniform([-0.3, 0.05, 0.30], [0.3, 0.35, 0.5]),
            rng.uniform([-0.3, 0.01, 0.23], [0.3, 0.05, 0.25]), np.array([0.0, -0.3, 0.0])]
    targets = [rng.uniform([-0.3, 0.1, 0.0], [0.3, 0.35, 0.2]), rng.uniform([-0.3, 0.1, 0.0], [0.3, 0.35, 0.1]),
               np.array([0.0, 0.4, 0.05]), np.array([0.0, 0.4, 0.0])]
    for eye, target in zip(eyes, targets):
      pose = look_at(eye, target)
      depth, cls = render(scene, pose)
      o, dirs, factor = camera_rays(intr, pose)
      t, lab, geom = mj_rays(model, np.asarray(o[0], np.float64), np.asarray(dirs, np.float64))
      ref = t * np.asarray(factor, np.float64)
      ref_cls = np.where(ref <= FAR, lab, -1)
      ref = np.where(ref <= FAR, ref, np.nan)
      err, mism = _agreement(np.asarray(depth).ravel(), np.asarray(cls).ravel(), ref, ref_cls)
      n_px += err.size
      n_ok += int((err <= 1e-4).sum())
      n_mism += int(mism.sum())
      r = np.flatnonzero(mism)
      assert_ties(polys_of(scene), [np.asarray(o[0])] * len(r), np.asarray(dirs)[r],
                  np.asarray(depth).ravel()[r] / np.asarray(factor)[r], model[3][geom[r]])
      n_both += int(((ref_cls >= 0) & (np.asarray(cls).ravel() >= 0)).sum())
  assert n_ok >= 0.999 * n_px
  assert n_mism <= max(1, 1e-4 * n_both)
  assert n_both > 0.5 * n_px


def test_per_ray_origins_and_inside_starts_match_mj_ray():
  """`cast_rays` with a different origin per ray, many of them inside objects or boards."""
  rng = np.random.default_rng(3)
  scene = random_scene(5, n_objects=16, tipped=0.4)
  m, d, label, index = mujoco_model(scene)
  polys = R.scene_polytopes(scene, LIB, SHELF)
  n = 600
  org = rng.uniform([-0.45, -0.3, -0.05], [0.45, 0.45, 0.3], (n, 3))
  valid = np.asarray(scene.valid)
  inside = rng.choice(np.flatnonzero(valid), 150)
  org[:150] = np.asarray(scene.pos)[inside] + rng.normal(scale=0.005, size=(150, 3))  # start inside objects
  org[150:180] = rng.uniform([-0.3, 0.05, -0.015], [0.3, 0.35, -0.005], (30, 3))  # inside the floor board
  dirs = rng.normal(size=(n, 3))
  dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
  hits = jax.jit(R.cast_rays)(polys, jnp.asarray(org, jnp.float32), jnp.asarray(dirs, jnp.float32))
  ref_t, ref_l, ref_i = np.full(n, np.inf), np.full(n, -1), np.full(n, -1)
  gid = np.zeros(1, np.int32)
  for i in range(n):
    x = mujoco.mj_ray(m, d, org[i], dirs[i], None, 1, -1, gid)
    if gid[0] >= 0:
      ref_t[i], ref_l[i], ref_i[i] = x, label[gid[0]], index[gid[0]]
  t = np.asarray(hits.t)
  assert np.array_equal(np.isfinite(t), np.isfinite(ref_t))
  fin = np.isfinite(ref_t)
  assert fin.sum() > 0.5 * n
  # float32 origins vs float64 in MuJoCo: rays are re-rounded, so allow 1e-5 m
  np.testing.assert_allclose(t[fin], ref_t[fin], atol=2e-5)
  lab = np.asarray(hits.label)
  mism = np.flatnonzero(lab != ref_l)
  assert len(mism) <= 0.03 * n  # upright objects stand exactly on the floor: exits through the base tie
  assert_ties(polys, org[mism], dirs[mism], t[mism], ref_i[mism])
  assert (np.asarray(hits.label)[:150] > 0).mean() > 0.9  # inside starts hit their own object's exit face


# ------------------------------------------------------------------------------- properties
def test_dense_and_culled_give_identical_hits():
  rng = np.random.default_rng(11)
  scene = random_scene(21, n_objects=18)
  polys = R.scene_polytopes(scene, LIB, SHELF)
  org = jnp.asarray(rng.uniform([-0.4, -0.4, 0.0], [0.4, 0.3, 0.3], (700, 3)), jnp.float32)
  d = rng.normal(size=(700, 3))
  d[:100] = np.eye(3)[rng.integers(0, 3, 100)] * rng.choice([-1.0, 1.0], (100, 1))  # axis-aligned
  dirs = jnp.asarray(d / np.linalg.norm(d, axis=1, keepdims=True), jnp.float32)
  t_max = jnp.asarray(rng.uniform(0.05, 1.0, 700), jnp.float32)
  out = {}
  for cfg in [R.CastConfig("dense"), R.CastConfig("culled"), R.CastConfig("culled", tile_shape=(1, 5), group_size=3),
              R.CastConfig("dense", chunk_size=128)]:
    out[cfg] = jax.jit(lambda p, o, u, tm, c=cfg: R.cast_rays(p, o, u, tm, c))(polys, org, dirs, t_max)
  ref = out[R.CastConfig("dense")]
  assert np.isfinite(np.asarray(ref.t)).mean() > 0.3
  assert (np.asarray(ref.t)[np.isfinite(np.asarray(ref.t))] <= np.asarray(t_max)[np.isfinite(np.asarray(ref.t))]).all()
  for cfg, h in out.items():
    np.testing.assert_array_equal(np.asarray(h.t), np.asarray(ref.t), err_msg=str(cfg))
    np.testing.assert_array_equal(np.asarray(h.index), np.asarray(ref.index), err_msg=str(cfg))
    np.testing.assert_array_equal(np.asarray(h.label), np.asarray(ref.label), err_msg=str(cfg))


def _assert_same_hits(h, ref, polys, origins, dirs, what):
  """Hits of two methods agree: same misses, distances to float rounding, and the same polytope except
  at genuine ties (both polytopes at the same distance)."""
  t, rt = np.asarray(h.t).ravel(), np.asarray(ref.t).ravel()
  assert np.array_equal(np.isfinite(t), np.isfinite(rt)), what
  fin = np.isfinite(rt)
  np.testing.assert_allclose(t[fin], rt[fin], rtol=1e-5, atol=1e-6, err_msg=what)
  mism = np.flatnonzero(np.asarray(h.index).ravel() != np.asarray(ref.index).ravel())
  assert len(mism) <= max(2, 1e-3 * t.size), (what, len(mism))
  o = np.broadcast_to(np.asarray(origins), np.asarray(dirs).shape)
  assert_ties(polys, o[mism], np.asarray(dirs)[mism], rt[mism], np.asarray(h.index).ravel()[mism])


def test_pallas_kernel_matches_dense():
  """The fused kernel (run in the Pallas interpreter here) against the dense XLA method: per-ray origins
  with odd tiles (padded to a power of two), axis-aligned rays and far limits; a view pool (one origin
  per tile); and `render_worlds` (the kernel under vmap)."""
  rng = np.random.default_rng(12)
  scene = random_scene(22, n_objects=18)
  polys = R.scene_polytopes(scene, LIB, SHELF)
  n = 300
  org = rng.uniform([-0.4, -0.4, 0.0], [0.4, 0.3, 0.3], (n, 3))
  centres = np.asarray(scene.pos)[np.asarray(scene.valid)]
  org[:40] = centres[np.arange(40) % len(centres)]  # rays starting inside objects
  d = rng.normal(size=(n, 3))
  d[40:90] = np.eye(3)[rng.integers(0, 3, 50)] * rng.choice([-1.0, 1.0], (50, 1))  # axis-aligned
  dirs = jnp.asarray(d / np.linalg.norm(d, axis=1, keepdims=True), jnp.float32)
  org = jnp.asarray(org, jnp.float32)
  t_max = jnp.asarray(rng.uniform(0.05, 1.0, n), jnp.float32)
  ref = R.cast_rays(polys, org, dirs, t_max, R.CastConfig("dense"))
  assert np.isfinite(np.asarray(ref.t)).mean() > 0.3
  hits = R.cast_rays(polys, org, dirs, t_max, R.CastConfig("pallas", tile_shape=(1, 5)))
  _assert_same_hits(hits, ref, polys, org, dirs, "per-ray origins")
  assert (np.asarray(hits.label)[:40] > 0).mean() > 0.9  # starts inside objects exit through them

  views = ViewPool.default(stride=16).subset(range(0, 300, 50))
  scenes = jax.tree.map(lambda *x: jnp.stack(x), scene, random_scene(23))
  dw, cw = R.render_worlds(scenes, views, LIB, SHELF, config=R.CastConfig("pallas"))
  dr, cr = R.render_worlds(scenes, views, LIB, SHELF, config=R.CastConfig("dense"))
  assert np.array_equal(np.isnan(np.asarray(dw)), np.isnan(np.asarray(dr)))
  np.testing.assert_allclose(np.asarray(dw), np.asarray(dr), rtol=1e-5, atol=1e-6)
  assert (np.asarray(cw) != np.asarray(cr)).mean() <= 1e-3
  assert (np.asarray(cr) > 0).mean() > 0.1  # the views see objects


@pytest.mark.parametrize("origin_shape", [(6, 3), (2, 3), (6, 20, 3)], ids=["per-tile", "per-group", "per-ray"])
def test_pallas_kernel_lowers_to_triton_for_cuda(origin_shape):
  """The kernel compiles to Triton IR for a CUDA target (cross-platform `jax.export`, no GPU needed):
  the interpreter tests above cannot catch constructs that Triton's lowering rejects. Vmapped too."""
  from jax import export  # pylint: disable=import-outside-toplevel

  from msmem_jax.sim import render_pallas as RP  # pylint: disable=import-outside-toplevel

  polys = R.scene_polytopes(random_scene(25), LIB, SHELF)
  n, t = 6, 20
  origins = jnp.zeros(origin_shape)
  args = (polys.planes, polys.lower, polys.upper, polys.valid, origins, jnp.ones((n, t, 3)), jnp.ones((n, t)))
  skip = [export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
  one = jax.jit(lambda *a: RP.nearest_hits(*a, interpret=False))
  text = export.export(one, platforms=["cuda"], disabled_checks=skip)(*args).mlir_module()
  assert "__gpu$xla.gpu.triton" in text
  worlds = jax.jit(jax.vmap(lambda *a: RP.nearest_hits(*a, interpret=False), in_axes=(0, 0, 0, 0, None, None, None)))
  stacked = [jnp.stack([x, x]) for x in args[:4]] + list(args[4:])
  assert "__gpu$xla.gpu.triton" in export.export(worlds, platforms=["cuda"], disabled_checks=skip)(*stacked).mlir_module()


def test_pallas_grouped_origins_equal_repeated_origins():
  """Origins shared by runs of consecutive tiles (a view's camera centre: one nearest-first order per
  origin) give the same hits as the origin repeated for every tile; a group count not dividing the tiles
  is refused."""
  from msmem_jax.sim import render_pallas as RP  # pylint: disable=import-outside-toplevel

  rng = np.random.default_rng(5)
  polys = R.scene_polytopes(random_scene(26, n_objects=14), LIB, SHELF)
  g, per, t = 3, 4, 16
  centres = jnp.asarray(rng.uniform([-0.3, -0.5, 0.05], [0.3, -0.3, 0.25], (g, 3)), jnp.float32)
  d = rng.normal(size=(g * per, t, 3)) + np.array([0.0, 3.0, 0.0])  # towards the shelf
  dirs = jnp.asarray(d / np.linalg.norm(d, axis=-1, keepdims=True), jnp.float32)
  t_max = jnp.full((g * per, t), 1.5, jnp.float32)
  args = (polys.planes, polys.lower, polys.upper, polys.valid)
  grouped = RP.nearest_hits(*args, centres, dirs, t_max, interpret=True)
  repeated = RP.nearest_hits(*args, jnp.repeat(centres, per, axis=0), dirs, t_max, interpret=True)
  assert np.isfinite(np.asarray(repeated[0])).mean() > 0.5
  np.testing.assert_array_equal(np.asarray(grouped[1]), np.asarray(repeated[1]))
  np.testing.assert_array_equal(np.asarray(grouped[0]), np.asarray(repeated[0]))
  with pytest.raises(ValueError, match="origins"):
    RP.nearest_hits(*args, jnp.zeros((5, 3)), dirs, t_max, interpret=True)  # 5 does not divide 12 tiles


def test_pallas_culling_bounds_are_lower_bounds():
  """`tile_order`'s per-tile bound never exceeds any ray's entry into the box (so skipping is exact),
  invalid polytopes sort last, and `plane_counts` keeps every distinct plane."""
  from msmem_jax.sim import render_pallas as RP  # pylint: disable=import-outside-toplevel

  rng = np.random.default_rng(5)
  scene = random_scene(24)
  polys = R.scene_polytopes(scene, LIB, SHELF)
  n_tiles, t_rays = 20, 16
  org = rng.uniform([-0.5, -0.5, -0.1], [0.5, 0.5, 0.4], (n_tiles, t_rays, 3))
  order, bound = RP.tile_order(polys.lower, polys.upper, polys.valid, jnp.asarray(org, jnp.float32))
  order, bound = np.asarray(order), np.asarray(bound)
  n_valid = int(np.asarray(polys.valid).sum())
  assert (np.diff(bound[:, :n_valid], axis=1) >= 0).all()
  assert np.isinf(bound[:, n_valid:]).all() and np.isfinite(bound[:, :n_valid]).all()
  assert not np.asarray(polys.valid)[order[:, n_valid:]].any()
  lo, hi = np.asarray(polys.lower, np.float64), np.asarray(polys.upper, np.float64)
  for i in range(n_tiles):  # brute force: closest point of every box to every ray origin of the tile
    for k in range(n_valid):
      j = order[i, k]
      near = np.clip(org[i], lo[j], hi[j])
      assert bound[i, k] <= np.linalg.norm(org[i] - near, axis=1).min() + 1e-7
  counts = np.asarray(RP.plane_counts(polys.planes))
  planes = np.asarray(polys.planes)
  for j in range(polys.count):
    distinct = {tuple(r) for r in planes[j]}
    assert {tuple(r) for r in planes[j, :counts[j]]} == distinct
  kinds = [c.kind for c in LIB.classes]
  box_slot = next(i for i in range(scene.capacity) if np.asarray(scene.valid)[i]
                  and kinds[int(scene.class_id[i]) - 1] == "box")
  assert counts[box_slot] <= 7  # a box tests its 6 planes (+ at most one repeat), not the library maximum


def _dot_precisions(fn, *args):
  """The ``precision`` of every dot_general in ``fn``'s jaxpr (sub-jaxprs included)."""
  import jax.extend  # pylint: disable=import-outside-toplevel

  out = []

  def walk(jaxpr):
    for eqn in jaxpr.eqns:
      if eqn.primitive.name == "dot_general":
        out.append(eqn.params["precision"])
      for sub in jax.extend.core.jaxprs_in_params(eqn.params):
        walk(sub)

  walk(jax.make_jaxpr(fn)(*args).jaxpr)
  return out


def test_geometric_products_ask_for_full_float32():
  """Scene transforms and camera rays request Precision.HIGHEST: at JAX's default a GPU runs float32 dots
  as TF32 (≈ 5e-4 relative error, ≈ 0.1 mm on a shelf), which CPU tests would never notice."""
  scene = random_scene(26)
  intr = Intrinsics(fx=60.0, fy=60.0, cx=32.0, cy=24.0, width=64, height=48)
  pose = look_at(np.array([0.0, -0.5, 0.2]), np.array([0.0, 0.2, 0.1]))
  for fn, args in [(lambda s: R.scene_polytopes(s, LIB, SHELF), (scene,)),
                   (lambda p: camera_rays(intr, p), (jnp.asarray(pose, jnp.float32),))]:
    precisions = _dot_precisions(fn, *args)
    assert precisions, "no products found"
    highest = jax.lax.Precision.HIGHEST
    assert all(p == (highest, highest) or p == highest for p in precisions), precisions


def test_unit_box_hand_computed_cases():
  """A single unit box [0,1]³: entry, exit from inside, parallel rays inside/outside a slab, behind."""
  lo, hi = jnp.zeros((1, 3)), jnp.ones((1, 3))
  box = R.Polytopes(R.box_planes(lo, hi), jnp.array([3]), jnp.array([True]), lo, hi)
  o = jnp.array([[-1.0, 0.5, 0.5], [0.5, 0.5, 0.5], [-1.0, 0.5, 1.5], [-1.0, 0.5, 1.0 - 1e-3], [2.0, 0.5, 0.5],
                 [0.5, 0.5, 3.0], [-1.0, -1.0, 0.5]])
  u = jnp.array([[1.0, 0, 0], [0, 0, -1.0], [1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [0, 0, -1.0],
                 [2 ** -0.5, 2 ** -0.5, 0]])
  for cfg in [R.CastConfig("dense"), R.CastConfig("culled")]:
    h = R.cast_rays(box, o, u, config=cfg)
    np.testing.assert_allclose(np.asarray(h.t), [1.0, 0.5, np.inf, 1.0, np.inf, 2.0, np.sqrt(2.0)], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(h.label), [3, 3, -1, 3, -1, 3, 3])
    np.testing.assert_array_equal(np.asarray(h.index), [0, 0, -1, 0, -1, 0, 0])
  # a scalar far limit cuts the hits beyond it; the single-ray form agrees
  h = R.cast_rays(box, o, u, t_max=1.2)
  np.testing.assert_array_equal(np.isfinite(np.asarray(h.t)), [True, True, False, True, False, False, False])
  one = R.cast_ray(box, o[0], u[0])
  assert float(one.t) == pytest.approx(1.0) and int(one.label) == 3


def test_invalid_slots_are_never_hit_and_removal_reveals_what_is_behind():
  scene = random_scene(2)
  pose = look_at([0.0, -0.3, 0.12], [0.0, 0.3, 0.12])
  intr = Intrinsics.from_fov(50.0, 64, 48)
  polys = R.scene_polytopes(scene, LIB, SHELF)
  ghost = int(np.flatnonzero(~np.asarray(scene.valid) & (np.asarray(scene.class_id) > 0))[0])
  o, dirs, _ = camera_rays(intr, pose)
  hits = R.cast_rays(polys, o[0], dirs)
  assert not np.any(np.asarray(hits.index) == ghost)
  # making the ghost valid makes it visible (so the test above could fail)
  shown = R.cast_rays(polys.replace(valid=polys.valid.at[ghost].set(True)), o[0], dirs)
  assert np.sum(np.asarray(shown.index) == ghost) > 50
  # empty scene → only the shelf (class 0) or nothing
  empty = Scene.empty(6)
  _, cls = R.render(empty, intr, pose, LIB, SHELF)
  assert set(np.unique(np.asarray(cls))) <= {0, -1} and (np.asarray(cls) == 0).mean() > 0.5
  _, cls = R.render(empty, intr, pose, LIB, SHELF, include_shelf=False)
  assert (np.asarray(cls) == -1).all()


def test_batched_forms_agree_with_single_view_and_stride():
  scene = random_scene(4)
  scenes = jax.tree.map(lambda *x: jnp.stack(x), scene, random_scene(9))
  intr = Intrinsics(fx=60.0, fy=60.0, cx=32.0, cy=24.0, width=64, height=48)
  views = ViewPool.create(viewpoint_pool()[::75], intr, stride=4)
  d_all, c_all = jax.jit(lambda s: R.render_views(s, views, LIB, SHELF))(scene)
  assert d_all.shape == (4, 12, 16) and c_all.dtype == jnp.int32
  for v in range(views.num_views):
    d1, c1 = R.render(scene, intr, views.poses[v], LIB, SHELF, stride=4)
    np.testing.assert_allclose(np.asarray(d1), np.asarray(d_all[v]), atol=2e-6)  # jit vs eager: last bits
    np.testing.assert_array_equal(np.asarray(c1), np.asarray(c_all[v]))
    # strided rays sample the full-resolution image at pixel centres (stride // 2 offset)
    dfull, cfull = R.render(scene, intr, views.poses[v], LIB, SHELF)
    np.testing.assert_allclose(np.asarray(dfull)[2::4, 2::4], np.asarray(d1), atol=2e-6)
    np.testing.assert_array_equal(np.asarray(cfull)[2::4, 2::4], np.asarray(c1))
  dw, cw = jax.jit(lambda s: R.render_worlds(s, views, LIB, SHELF))(scenes)
  assert dw.shape == (2, 4, 12, 16)
  np.testing.assert_allclose(np.asarray(dw[0]), np.asarray(d_all), atol=2e-6)
  d2, c2 = R.render_views(jax.tree.map(lambda x: x[1], scenes), views, LIB, SHELF)
  np.testing.assert_allclose(np.asarray(dw[1]), np.asarray(d2), atol=2e-6)
  np.testing.assert_array_equal(np.asarray(cw[1]), np.asarray(c2))
  assert not np.array_equal(np.asarray(cw[0]), np.asarray(cw[1]))
  # library=None / shelf=None mean default_library() / ShelfSpec()
  d0, c0 = R.render(scene, intr, views.poses[0], stride=4)
  np.testing.assert_array_equal(np.asarray(c0), np.asarray(c_all[0]))
  # a far clip shorter than the scene removes returns
  dn, cn = R.render(scene, intr, views.poses[0], LIB, SHELF, far=0.3)
  assert np.all(np.asarray(dn)[np.isfinite(np.asarray(dn))] <= 0.3)
  assert np.array_equal(np.isnan(np.asarray(dn)), np.asarray(cn) == -1)


def test_scene_polytopes_contain_the_transformed_vertices():
  scene = random_scene(6, tipped=1.0)
  polys = R.scene_polytopes(scene, LIB, SHELF)
  assert polys.count == scene.capacity + 5 and polys.num_planes == max(len(c.planes) for c in LIB.classes)
  rot = np.asarray(R.quat_to_mat(scene.quat))
  for i in np.flatnonzero(np.asarray(scene.valid)):
    c = LIB.classes[int(scene.class_id[i]) - 1]
    v = np.asarray(c.vertices) @ rot[i].T + np.asarray(scene.pos[i])
    pl = np.asarray(polys.planes[i])
    slack = v @ pl[:, :3].T - pl[:, 3]
    assert slack.max() < 1e-5  # every vertex inside every plane
    assert (np.abs(slack) < 1e-5).sum(0).min() >= 3  # every plane touches ≥ 3 vertices (a real face)
    np.testing.assert_allclose(np.asarray(polys.lower[i]), v.min(0), atol=1e-6)
  assert np.array_equal(np.asarray(polys.label[-5:]), np.zeros(5))
  q = np.asarray(R.quat_to_mat(jnp.array([[np.cos(0.3), 0, 0, np.sin(0.3)]])))[0]
  np.testing.assert_allclose(q, [[np.cos(0.6), -np.sin(0.6), 0], [np.sin(0.6), np.cos(0.6), 0], [0, 0, 1]], atol=1e-6)


def test_bad_inputs_raise_value_errors_naming_the_argument():
  scene = random_scene(0)
  intr = Intrinsics.from_fov(50.0, 32, 24)
  pose = look_at([0.0, -0.3, 0.1], [0.0, 0.2, 0.1])
  polys = R.scene_polytopes(scene, LIB, SHELF)
  with pytest.raises(ValueError, match="intrinsics"):
    R.render(scene, (60.0, 60.0, 16, 12, 32, 24), pose, LIB)
  with pytest.raises(ValueError, match="pose"):
    R.render(scene, intr, jnp.eye(3), LIB)
  with pytest.raises(ValueError, match="scene.pos"):
    R.render(scene.replace(pos=scene.pos[:, :2]), intr, pose, LIB)
  with pytest.raises(ValueError, match="scenes"):
    R.render_worlds(scene, ViewPool.create(pose[None], intr, 4), LIB)
  with pytest.raises(ValueError, match="directions"):
    R.cast_rays(polys, jnp.zeros(3), jnp.zeros((4, 2)))
  with pytest.raises(ValueError, match="origins"):
    R.cast_rays(polys, jnp.zeros((3, 3)), jnp.ones((4, 3)))
  with pytest.raises(ValueError, match="t_max"):
    R.cast_rays(polys, jnp.zeros(3), jnp.ones((4, 3)), t_max=jnp.ones(5))
  with pytest.raises(ValueError, match="method"):
    R.CastConfig(method="bvh")
  assert R.resolve_method("auto") == ("pallas" if jax.default_backend() == "gpu" else "dense")
  assert R.resolve_method("culled") == "culled"
  with pytest.raises(ValueError, match="tile_shape"):
    R.CastConfig(tile_shape=(0, 4))
  with pytest.raises(ValueError, match="far"):
    R.render(scene, intr, pose, LIB, far=-1.0)
  with pytest.raises(ValueError, match="library"):
    R.scene_polytopes(scene, library="groceries")
  with pytest.raises(ValueError, match="stride"):
    R.render(scene, intr, pose, LIB, stride=100)
  assert dataclasses.replace(R.CastConfig(), chunk_size=None).chunk_size is None
