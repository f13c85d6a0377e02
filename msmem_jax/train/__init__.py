"""Training: jitted optax training loops for the `msmem_jax.models` networks, and orbax checkpoints that carry
the model's ``config.json`` next to its weights. Nothing here imports MuJoCo or trimesh."""
