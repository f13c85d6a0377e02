"""Evaluation: closed-loop episodes that join the agent (`msmem_jax.planner`) and the simulator (`msmem_jax.sim`),
their metrics (IoU, displacement, drops, calibration) and figures; saved episodes (`episode_io`) and mapping from
recorded frames (`recorded`, ``msmem map``).

Importing this package loads MuJoCo.
"""

from msmem_jax.eval.episodes import POLICIES
from msmem_jax.eval.episodes import EpisodeConfig
from msmem_jax.eval.episodes import EpisodeResult
from msmem_jax.eval.episodes import StepLog
from msmem_jax.eval.episodes import run_episode
from msmem_jax.eval.episodes import run_episodes
from msmem_jax.eval.episode_io import load_episode
from msmem_jax.eval.episode_io import save_episode
