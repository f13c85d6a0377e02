"""Training: a generic jitted optax training loop for the `msmem_jax.models` networks, and orbax checkpoints that
carry the model's ``config.json`` next to its weights.

* `loop` — `fit` trains an NNX module given as ``graphdef`` + params (`nnx.split`) on a pure
  ``loss_fn(model, batch, step, rng) → (loss, metrics)`` over a positionable `BatchSource` (`ArrayBatches` for
  in-memory arrays): AdamW with warmup-cosine learning rate and global-norm clipping (`TrainConfig`), periodic
  validation, ``metrics.jsonl`` and ``curves.png``, checkpoints, and ``resume=True`` that continues exactly where
  the last checkpoint left off. The module docstring shows how a network plugs in.
* `checkpoint` — atomic, checksummed checkpoints of any pytree (`save`, `latest`, `steps`, `restore` into a
  target structure with shape / dtype / config checks, `load_config`).
* `runs` — what the networks' training jobs share around `fit`: presets, the scene split, the run folder's
  ``config.json`` with every command, the one-line summary.
* `grasp` — training FE-vMF on the grasp data (``msmem train fevmf``).
* `observation` — training the observation CNABU σ_o: the recursive loss over view sequences
  (`ObservationLoss`), batches of a map dataset (`SequenceBatches`), presets (`ObservationTrainConfig`) and
  `train_observation` (``msmem train observation``).

Nothing here imports MuJoCo, trimesh or the simulator side (`sim`, `data`, `eval`).
"""

from msmem_jax.train.checkpoint import Restored
from msmem_jax.train.checkpoint import checkpoint_path
from msmem_jax.train.checkpoint import latest
from msmem_jax.train.checkpoint import load_config
from msmem_jax.train.checkpoint import read_manifest
from msmem_jax.train.checkpoint import restore
from msmem_jax.train.checkpoint import save
from msmem_jax.train.checkpoint import steps
from msmem_jax.train.checkpoint import verify
from msmem_jax.train.loop import ArrayBatches
from msmem_jax.train.loop import BatchSource
from msmem_jax.train.loop import FitResult
from msmem_jax.train.loop import TrainConfig
from msmem_jax.train.loop import TrainState
from msmem_jax.train.loop import evaluate
from msmem_jax.train.loop import fit
from msmem_jax.train.loop import init_state
from msmem_jax.train.loop import make_eval_step
from msmem_jax.train.loop import make_optimizer
from msmem_jax.train.loop import make_train_step
from msmem_jax.train.loop import plot_curves
from msmem_jax.train.loop import read_metrics
from msmem_jax.train.observation import ObservationLoss
from msmem_jax.train.observation import ObservationTrainConfig
from msmem_jax.train.observation import SequenceBatches
from msmem_jax.train.observation import train_observation
