r"""Point Transformer V3 (Wu et al., CVPR 2024) in Flax NNX, on padded point sets with static shapes.

FE-vMF's backbone (issue 16; its heads and loss come next). A U-Net of serialised-attention blocks over the
belief's surface points:

* **Input** per sample: ``N`` points (a ``valid`` mask pads them), their integer ``grid_coord`` ``(N, 3)`` (one
  point per voxel; the belief's voxel index) and per-point features ``(N, in_features)``.
* **Stem**: a submanifold sparse convolution (kernel ``stem_kernel``, PTv3: 5) → LayerNorm → GELU.
* **Encoder stages** s = 0 … S − 1: stage s > 0 starts with a stride-2 grid pooling (Linear → segment max over
  the points of a parent cell → LayerNorm → GELU; `ptv3_ops.grid_pool`); then ``enc_depths[s]`` blocks.
* **Block** (pre-norm): x ← x + xCPE(x) (sparse conv, kernel ``cpe_kernel`` → Linear → LayerNorm);
  x ← x + Attn(LN(x)) — multi-head attention inside patches of ``patch_size`` consecutive points of one
  serialisation order, block j of a stage using ``orders[j mod 4]`` (z, z-trans, hilbert, hilbert-trans:
  consecutive blocks see different neighbourhoods); x ← x + MLP(LN(x)) (ratio ``mlp_ratio``, GELU).
* **Decoder stages** s = S − 2 … 0: unpooling (Linear → LayerNorm → GELU of the skip features plus the same of
  the coarse features gathered back by each point's parent) then ``dec_depths[s]`` blocks. The output is the
  per-point features at input resolution, ``(N, dec_channels[0])``; rows of invalid points are zero.

Deviations from the reference, named: LayerNorm replaces BatchNorm in the stem, pooling and unpooling (padded
points must not enter batch statistics, and episodes run one scene at a time); no drop-path; the serialisation
orders are not shuffled (deterministic in training and evaluation); each level has a static number of rows
(``N``, or a ``pool_fraction`` of the finer level's: the coarse levels hold fewer valid rows); patches are padded with masked slots rather
than with copies of real points. Configurations: `PTv3Config.cpu` (trains on a 2-core CPU) and
`PTv3Config.paper` (the reference's ScanNet widths and depths, ≈ 46 M parameters, for a GPU).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from msmem_jax.models import ptv3_ops as O

__all__ = ["Block", "PTv3", "PTv3Config", "SparseConv", "parameter_count"]


@dataclasses.dataclass(frozen=True)
class PTv3Config:
  """The architecture (hashable: part of the module's static graph).

  Attributes:
    in_features: per-point input features.
    enc_depths, enc_channels, enc_heads: blocks, channels and attention heads of each encoder stage.
    dec_depths, dec_channels, dec_heads: the same for decoder stages 0 … S − 2 (stage s receives stage s + 1).
    patch_size: points per attention patch.
    mlp_ratio: hidden width of the blocks' MLP over the channels.
    depth: bits per axis of the input grid coordinates (≤ 10); stage s serialises at ``depth − s`` bits.
    orders: the serialisation orders the blocks of a stage cycle through.
    stem_kernel, cpe_kernel: odd kernel sizes of the stem's and the blocks' sparse convolutions.
    pool_fraction: rows each pooling keeps, as a fraction of the finer level's rows (None: all of them, always
      enough). Surface points shrink about 4× per pooling, so 0.5 is safe for them and halves the deep levels'
      cost each time; parents past a level's rows are dropped (``return_overflow`` reports it).
  """

  in_features: int = 8
  enc_depths: tuple[int, ...] = (1, 1, 1)
  enc_channels: tuple[int, ...] = (16, 32, 64)
  enc_heads: tuple[int, ...] = (1, 2, 4)
  dec_depths: tuple[int, ...] = (1, 1)
  dec_channels: tuple[int, ...] = (32, 32)
  dec_heads: tuple[int, ...] = (2, 2)
  patch_size: int = 64
  mlp_ratio: int = 4
  depth: int = 10
  orders: tuple[str, ...] = O.ORDERS
  stem_kernel: int = 5
  cpe_kernel: int = 3
  pool_fraction: float | None = None

  def __post_init__(self):
    s = len(self.enc_depths)
    if s < 1 or len(self.enc_channels) != s or len(self.enc_heads) != s:
      raise ValueError("PTv3Config: enc_depths, enc_channels and enc_heads need one entry per stage (≥ 1)")
    if not len(self.dec_depths) == len(self.dec_channels) == len(self.dec_heads) == s - 1:
      raise ValueError(f"PTv3Config: {s} encoder stages need {s - 1} decoder stages in dec_depths, dec_channels, "
                       "dec_heads")
    for c, h in zip(self.enc_channels + self.dec_channels, self.enc_heads + self.dec_heads):
      if c < 1 or h < 1 or c % h:
        raise ValueError(f"PTv3Config: channels {c} must be a positive multiple of heads {h}")
    if not 1 <= s <= self.depth <= O.MAX_DEPTH:
      raise ValueError(f"PTv3Config.depth must lie in [stages, {O.MAX_DEPTH}], got {self.depth} for {s} stages")
    for o in self.orders:
      if o not in O.ORDERS:
        raise ValueError(f"PTv3Config.orders: unknown {o!r}; choose from {O.ORDERS}")
    for name in ("in_features", "patch_size", "mlp_ratio"):
      if int(getattr(self, name)) < 1:
        raise ValueError(f"PTv3Config.{name} must be positive, got {getattr(self, name)}")
    if self.pool_fraction is not None and not 0.0 < float(self.pool_fraction) <= 1.0:
      raise ValueError(f"PTv3Config.pool_fraction must lie in (0, 1] or be None, got {self.pool_fraction!r}")
    for name in ("stem_kernel", "cpe_kernel"):
      k = int(getattr(self, name))
      if k < 1 or k % 2 == 0:
        raise ValueError(f"PTv3Config.{name} must be a positive odd size, got {k}")

  @property
  def out_features(self) -> int:
    return self.dec_channels[0] if self.dec_channels else self.enc_channels[0]

  @classmethod
  def cpu(cls, in_features: int = 8) -> "PTv3Config":
    """Three stages, one block each, 16–64 channels (≈ 0.3 M parameters): trains on a 2-core CPU."""
    return cls(in_features=in_features)

  @classmethod
  def paper(cls, in_features: int = 8) -> "PTv3Config":
    """The reference's ScanNet configuration (five stages, 32–512 channels, patches of 1024; ≈ 46 M), each pooling
    keeping half the rows (with all of them, 10⁴ points need tens of GB: BENCHMARKS.md)."""
    return cls(in_features=in_features, enc_depths=(2, 2, 2, 6, 2), enc_channels=(32, 64, 128, 256, 512),
               enc_heads=(2, 4, 8, 16, 32), dec_depths=(2, 2, 2, 2), dec_channels=(64, 64, 128, 256),
               dec_heads=(4, 4, 8, 16), patch_size=1024, pool_fraction=0.5)


def _level(grid_coord, valid, depth: int, orders, kernel: int):
  """``(table (B, N, K³), order (B, O, N))`` of one level, batched."""
  table = jax.vmap(lambda g, v: O.neighbour_table(g, v, depth, kernel))(grid_coord, valid)
  order = jax.vmap(lambda g, v: O.serialize(g, v, depth, orders)[1])(grid_coord, valid)
  return table, order


class SparseConv(nnx.Module):
  """A submanifold sparse convolution ``(B, N, C) → (B, N, C')`` over a `ptv3_ops.neighbour_table`."""

  def __init__(self, in_features: int, out_features: int, kernel: int, *, use_bias: bool = True, rngs: nnx.Rngs):
    k3 = kernel ** 3
    scale = 1.0 / np.sqrt(k3 * in_features)
    self.kernel = nnx.Param(jax.random.uniform(rngs.params(), (k3, in_features, out_features), jnp.float32,
                                               -scale, scale))
    self.bias = nnx.Param(jnp.zeros((out_features,), jnp.float32)) if use_bias else None

  def __call__(self, x, table):
    w = self.kernel[...]
    b = None if self.bias is None else self.bias[...]
    return jax.vmap(lambda f, t: O.sparse_conv(f, t, w, b))(x, table)


class Block(nnx.Module):
  """xCPE, serialised patch attention and an MLP, each a pre-norm residual branch (module docstring)."""

  def __init__(self, channels: int, heads: int, config: PTv3Config, *, rngs: nnx.Rngs):
    c = channels
    self.heads = heads
    self.patch_size = config.patch_size
    self.cpe = SparseConv(c, c, config.cpe_kernel, rngs=rngs)
    self.cpe_linear = nnx.Linear(c, c, rngs=rngs)
    self.cpe_norm = nnx.LayerNorm(c, epsilon=1e-5, rngs=rngs)
    self.norm1 = nnx.LayerNorm(c, epsilon=1e-5, rngs=rngs)
    self.qkv = nnx.Linear(c, 3 * c, rngs=rngs)
    self.proj = nnx.Linear(c, c, rngs=rngs)
    self.norm2 = nnx.LayerNorm(c, epsilon=1e-5, rngs=rngs)
    self.fc1 = nnx.Linear(c, config.mlp_ratio * c, rngs=rngs)
    self.fc2 = nnx.Linear(config.mlp_ratio * c, c, rngs=rngs)

  def __call__(self, x, table, order, valid):
    b, n, c = x.shape
    x = x + self.cpe_norm(self.cpe_linear(self.cpe(x, table)))
    qkv = self.qkv(self.norm1(x)).reshape(b, n, 3, self.heads, c // self.heads)
    att = jax.vmap(lambda q, k, v, o, m: O.patch_attention(q, k, v, o, m, self.patch_size))(
        qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2], order, valid)
    x = x + self.proj(att.reshape(b, n, c))
    x = x + self.fc2(jax.nn.gelu(self.fc1(self.norm2(x)), approximate=False))
    return jnp.where(valid[..., None], x, 0.0)


class _Act(nnx.Module):
  """Linear → LayerNorm → GELU (the pooling / unpooling projections)."""

  def __init__(self, in_features: int, out_features: int, *, rngs: nnx.Rngs):
    self.linear = nnx.Linear(in_features, out_features, rngs=rngs)
    self.norm = nnx.LayerNorm(out_features, epsilon=1e-5, rngs=rngs)

  def __call__(self, x):
    return jax.nn.gelu(self.norm(self.linear(x)), approximate=False)


class PTv3(nnx.Module):
  """Point Transformer V3: ``(grid_coord (B, N, 3), features (B, N, F), valid (B, N)) → (B, N, C_out)``."""

  def __init__(self, config: PTv3Config, *, rngs: nnx.Rngs):
    if not isinstance(config, PTv3Config):
      raise ValueError(f"config must be a PTv3Config, got {type(config).__name__}")
    self.config = config
    cfg = config
    ch = cfg.enc_channels
    self.stem = SparseConv(cfg.in_features, ch[0], cfg.stem_kernel, use_bias=False, rngs=rngs)
    self.stem_norm = nnx.LayerNorm(ch[0], epsilon=1e-5, rngs=rngs)
    self.pool = nnx.List([_Act(ch[s - 1], ch[s], rngs=rngs) for s in range(1, len(ch))])
    self.enc = nnx.List([nnx.List([Block(ch[s], cfg.enc_heads[s], cfg, rngs=rngs) for _ in range(cfg.enc_depths[s])])
                         for s in range(len(ch))])
    up_in = [cfg.dec_channels[s + 1] if s + 1 < len(cfg.dec_channels) else ch[-1] for s in range(len(ch) - 1)]
    self.unpool_skip = nnx.List([_Act(ch[s], cfg.dec_channels[s], rngs=rngs) for s in range(len(ch) - 1)])
    self.unpool_up = nnx.List([_Act(up_in[s], cfg.dec_channels[s], rngs=rngs) for s in range(len(ch) - 1)])
    self.dec = nnx.List([nnx.List([Block(cfg.dec_channels[s], cfg.dec_heads[s], cfg, rngs=rngs)
                                   for _ in range(cfg.dec_depths[s])]) for s in range(len(ch) - 1)])

  def __call__(self, grid_coord, features, valid, return_overflow: bool = False):
    """Per-point features ``(B, N, C_out)`` (and, with ``return_overflow``, ``(B,)`` bool: a pooling dropped
    parents because ``pool_fraction`` left too few rows)."""
    cfg = self.config
    grid = jnp.asarray(grid_coord, jnp.int32)
    valid = jnp.asarray(valid, bool)
    x = jnp.where(valid[..., None], jnp.asarray(features, jnp.float32), 0.0)
    stem_table = jax.vmap(lambda g, v: O.neighbour_table(g, v, cfg.depth, cfg.stem_kernel))(grid, valid)
    x = jax.nn.gelu(self.stem_norm(self.stem(x, stem_table)), approximate=False)
    x = jnp.where(valid[..., None], x, 0.0)
    levels, skips, clusters = [], [], []
    overflow = jnp.zeros(grid.shape[:1], bool)
    for s, blocks in enumerate(self.enc):
      depth = cfg.depth - s
      if s > 0:
        rows = grid.shape[1] if cfg.pool_fraction is None else max(1, math.ceil(grid.shape[1] * cfg.pool_fraction))
        pool = jax.vmap(lambda g, v, d=depth + 1, m=int(rows): O.grid_pool(g, v, d, m))(grid, valid)
        overflow = overflow | pool.overflow
        h = self.pool[s - 1](x)
        x = jax.vmap(O.pool_features)(h, pool)
        x = jnp.where(pool.valid[..., None], x, 0.0)
        grid, valid = pool.grid_coord, pool.valid
        clusters.append(pool.cluster)
      table, order = _level(grid, valid, depth, cfg.orders, cfg.cpe_kernel)
      for j, block in enumerate(blocks):
        x = block(x, table, order[:, j % len(cfg.orders)], valid)
      levels.append((table, order, valid))
      skips.append(x)
    for s in range(len(self.dec) - 1, -1, -1):
      table, order, valid = levels[s]
      up = self.unpool_up[s](x)
      up = jnp.concatenate([up, jnp.zeros_like(up[:, :1])], axis=1)  # row M: the parent of invalid points
      x = self.unpool_skip[s](skips[s]) + jnp.take_along_axis(up, clusters[s][..., None], axis=1)
      x = jnp.where(valid[..., None], x, 0.0)
      for j, block in enumerate(self.dec[s]):
        x = block(x, table, order[:, j % len(cfg.orders)], valid)
    return (x, overflow) if return_overflow else x


def parameter_count(module: nnx.Module) -> int:
  """Number of scalars in the module's `nnx.Param`\\ s."""
  return int(sum(np.size(p) for p in jax.tree.leaves(nnx.state(module, nnx.Param))))
