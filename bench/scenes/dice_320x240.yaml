# scenes/dice.yaml at half size (320x240, the same Kinect v2 crop field of view): the CPU learning runs of
# BENCHMARKS.md, whose tiny PPN reads 320 px anyway. Pixel quantities (principal-point jitter,
# min_diameter_px, shift, blur) are halved so the 3D scene and the look are those of scenes/dice.yaml.
# Wooden dice on real-photo backgrounds: 1 to 5 identical dice per image (section 3.5.2).
name: dice
seed: 1
camera:
  preset: kinect_v2_color_crop     # 640x480 resized, field of view kept
  width: 320
  height: 240
  intrinsics_jitter: {focal: 0.01, principal_px: 1.0}
objects:
  classes: [die]
  count: [1, 5]
pose:
  mode: frustum                    # Eq. 3.12 with lateral bounds growing with depth
  z: [0.15, 0.6]                   # metres: a table in front of the sensor
  min_in_view: 0.8
  rotation: uniform
lighting:
  count: [1, 3]
  intensity_w: [10, 60]
  color_temperature_k: [3000, 7500]
  elevation_deg: [15, 85]
  distance_m: [0.5, 2.0]
  ambient: [0.05, 0.4]
materials:
  hue_jitter: 0.02
  saturation_jitter: 0.15
  value_jitter: 0.15
  roughness: [0.4, 0.9]
  specular: [0.1, 0.4]
background:
  source: builtin                  # or a VOCdevkit/VOC2012 folder, or any folder of images
augmentation:
  shift_px: 12
  rotate_deg: 15
  contrast: [0.8, 1.2]
  saturation: [0.8, 1.2]
  hue: 0.02
  exposure_stops: [-0.5, 0.5]
  noise_std: 0.01
  blur_sigma_px: [0.0, 0.4]
# exposure: not given, so the defaults: auto-exposure of the rendered objects to a median of
# 128 (sRGB) +- 0.5 stop per image, highlights protected (docs/exposure.md)
output:
  images: 2500
  shard_size: 250
  image_format: jpg
  splits: {train: 0.8, val: 0.2}
render:
  renderer: blender
  preset: fast
