"""Make the shipped recorded-frames example (assets/frames_example): a seeded shelf scene seen by a few cameras.

The scene is the start scene of ``msmem run --seed SEED`` (`eval.mapping.evaluation_scene` on the ``small``
preset's scene distribution: sampled, then settled in C MuJoCo). Each camera is a pose of MEM's 300-view pool
(`geometry.viewpoint_pool`) with MEM's 58° vertical field of view at a reduced resolution; the simulator's ray
caster (`sim.render`, stride 1) gives optical-axis depth and class ids, written by `msmem_jax.io.write_frames` as
a recorded-frames folder: 16-bit depth PNGs in millimetres (0: no return), 8-bit label PNGs (255: no label),
``poses.json``, ``intrinsics.json``, ``classes.json`` (the library's names) and a ``README.txt`` that says how
the folder was made. The invocation that made the shipped folder (docs/recorded_frames.md):

  python experiments/make_frames_example.py --out assets/frames_example

Then ``msmem map --frames assets/frames_example`` maps it.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402

#: The default cameras: pool views right of centre, left, right and low in the middle (index into the 300 views).
VIEWS = (245, 215, 275, 150)

README = """Recorded-frames example for `msmem map` (format: docs/recorded_frames.md, msmem_jax/io.py).

Made by the simulator, not a real camera:

  {command}

Scene: the start scene of `msmem run --seed {seed}` (small preset's scene distribution, settled in C MuJoCo).
Cameras: views {views} of MEM's 300-view pool, {width}x{height} pixels, 58 degree vertical field of view.

  intrinsics.json   fx, fy, cx, cy, width, height (pixels)
  poses.json        camera-to-world 4x4 per frame (OpenCV axes: x right, y down, z forward; metres)
  depth/NAME.png    16-bit optical-axis depth in millimetres, 0 = no return
  labels/NAME.png   8-bit class ids (0 = background, 1..14 objects), 255 = no label
  classes.json      the name of every class id

Map it:  msmem map --frames {out}
"""


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--out", default="assets/frames_example", help="the folder (default: %(default)s)")
  parser.add_argument("--seed", type=int, default=0, help="the scene's seed (default: %(default)s)")
  parser.add_argument("--views", default=",".join(map(str, VIEWS)),
                      help="comma-separated pool views, one frame each (default: %(default)s)")
  parser.add_argument("--width", type=int, default=320, help="image width in pixels (default: %(default)s)")
  parser.add_argument("--height", type=int, default=240, help="image height in pixels (default: %(default)s)")
  args = parser.parse_args(argv)

  from msmem_jax import configs
  from msmem_jax.eval.mapping import evaluation_scene
  from msmem_jax.geometry.camera import MEM_FOVY_DEG, Intrinsics, viewpoint_pool
  from msmem_jax.io import atomic_write, write_frames
  from msmem_jax.sim.library import default_library
  from msmem_jax.sim.render import render

  views = [int(v) for v in args.views.split(",")]
  preset = configs.get("small")
  library = default_library()
  scene = evaluation_scene(args.seed, preset)
  intr = Intrinsics.from_fov(MEM_FOVY_DEG, args.width, args.height)
  poses = np.asarray(viewpoint_pool(), np.float64)[views]
  depth, labels = [], []
  for pose in poses:
    d, c = render(scene, intr, pose.astype(np.float32), library, preset.episode.shelf)
    depth.append(np.asarray(d))
    labels.append(np.asarray(c))
  frames = write_frames(args.out, intr, poses, np.stack(depth), np.stack(labels), class_names=library.names)
  command = shlex.join(["python", "experiments/make_frames_example.py"] + (sys.argv[1:] if argv is None else argv))
  text = README.format(command=command, seed=args.seed, views=", ".join(map(str, views)), width=args.width,
                       height=args.height, out=args.out)
  atomic_write(os.path.join(args.out, "README.txt"), text.encode())
  size = sum(os.path.getsize(os.path.join(r, n)) for r, _, names in os.walk(args.out) for n in names)
  print(f"wrote {len(frames)} frames ({args.width}x{args.height}) to {args.out}: {size / 1e3:.0f} kB")
  return 0


if __name__ == "__main__":
  sys.exit(main())
