# The twelve animal toys (parent and child giraffe, zebra, lion, elephant, tiger, rhino):
# 1 to 5 different toys per image (section 3.5.2).
name: animal_toys
seed: 2
camera:
  preset: kinect_v2_color_crop
  intrinsics_jitter: {focal: 0.01, principal_px: 2.0}
objects:
  classes: [giraffe_parent, giraffe_child, zebra_parent, zebra_child, lion_parent, lion_child,
            elephant_parent, elephant_child, tiger_parent, tiger_child, rhino_parent, rhino_child]
  count: [1, 5]
pose:
  mode: frustum
  z: auto                          # from "fully in view" to "diameter spans min_diameter_px"
  z_far: shared                    # Eq. 3.12's one d_zmax: the child toys look smaller than their parents
  min_diameter_px: 64
  min_in_view: 0.8
  rotation: uniform
lighting:
  count: [1, 3]
background:
  source: builtin
augmentation:
  shift_px: 24
  rotate_deg: 15
  contrast: [0.8, 1.2]
  saturation: [0.8, 1.2]
  hue: 0.02
# exposure: not given, so the defaults: auto-exposure of the rendered objects to a median of
# 128 (sRGB) +- 0.5 stop per image, highlights protected (docs/exposure.md)
output:
  images: 5000
  shard_size: 250
  splits: {train: 0.8, val: 0.2}
render:
  renderer: blender
  preset: fast
