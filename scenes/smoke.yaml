# Tiny and fast, for tests and quick checks: 160x120, one or two dice, a handful of images.
name: smoke
seed: 7
camera:
  width: 160
  height: 120
  K: [[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]]
objects:
  classes: [die]
  count: [1, 2]
pose:
  mode: frustum
  z: [0.08, 0.2]
  min_in_view: 0.8
lighting:
  count: [1, 2]
output:
  images: 8
  shard_size: 4
  image_format: png
render:
  renderer: blender
  preset: fast
  samples: 4
