# Off-trail driving over rolling grassy hills with oaks, shrubs and fallen logs (after the
# CA Hills site).
name: grass-hills
description: Rolling hills of dry and green grass with scattered oaks, shrubs, rocks and fallen logs.
view_distance: 80
terrain:
  resolution: 0.5
  relief:
    - {wavelength: 150, amplitude: 7.0}
    - {wavelength: 45, amplitude: 1.5}
    - {wavelength: 10, amplitude: 0.12}
ground:
  base: {class: grass, color: [150, 130, 70], color2: [214, 192, 120], texture: grass, texture_scale: 1.8, contrast: 1.2}
  layers:
    - {name: green_grass, class: grass, color: [84, 112, 46], color2: [140, 166, 80], texture: grass, texture_scale: 1.4, contrast: 1.2, coverage: 0.35, patch_size: 14}
    - {name: bare_dirt, class: dirt, color: [112, 90, 62], color2: [168, 142, 104], texture: dirt, texture_scale: 1.5, coverage: 0.1, patch_size: 4}
trail:
  present: false
  curviness: 0.03
objects:
  - kind: tree
    density: 0.35
    height: [6, 11]
    radius: [2.5, 4.5]
    clumping: 0.7
    material: {color: [38, 62, 28], color2: [88, 112, 50], texture: leaves, texture_scale: 1.6, contrast: 2.0}
    trunk: {color: [60, 48, 38], color2: [104, 88, 70], texture: bark, texture_scale: 0.8}
  - kind: bush
    density: 1.0
    height: [0.8, 1.8]
    radius: [0.7, 1.6]
    clumping: 0.6
    path_side: 1.5
    material: {color: [46, 70, 30], color2: [104, 124, 58], texture: leaves, texture_scale: 0.9, contrast: 2.0}
  - kind: log
    density: 0.15
    height: [3, 8]
    radius: [0.2, 0.4]
    path_side: 0.4
    material: {color: [86, 70, 56], color2: [150, 128, 104], texture: bark, texture_scale: 1.0, contrast: 1.2}
  - kind: rock
    density: 0.2
    height: [0.5, 1.2]
    radius: [0.5, 1.2]
    clumping: 0.5
    material: {color: [100, 98, 92], color2: [170, 166, 156], texture: rock, texture_scale: 1.5, contrast: 1.2}
driving:
  mode: off_trail
  clearance: 1.0
lighting:
  sun_elevation: 35
  sun_azimuth: 60
  ambient: 0.4
  sky_zenith: [85, 135, 205]
  sky_horizon: [190, 205, 222]
  clouds: 0.45
  shadow_strength: 0.6
haze:
  distance: 180
  color: [190, 200, 212]
