# The forest trail with things its drive never shows: orange sandstone boulders and
# blue-grey cacti beside the trail, kinds absent from forest-trail. A model trained on
# forest-trail that is scored here meets unfamiliar obstacles (uncertainty tests).
name: forest-novel
description: The forest trail with orange boulders and blue-grey cacti beside it, kinds never seen in forest-trail.
view_distance: 60
terrain:
  resolution: 0.5
  relief:
    - {wavelength: 80, amplitude: 3.0}
    - {wavelength: 25, amplitude: 0.8}
    - {wavelength: 6, amplitude: 0.08}
ground:
  base: {class: grass, color: [62, 92, 38], color2: [118, 142, 62], texture: grass, texture_scale: 1.6, contrast: 1.2}
  layers:
    - {name: leaf_litter, class: dirt, color: [78, 58, 36], color2: [132, 102, 64], texture: leaves, texture_scale: 1.2, coverage: 0.35, patch_size: 7}
    - {name: ferns, class: low_vegetation, color: [70, 110, 40], color2: [130, 160, 70], texture: grass, texture_scale: 0.9, contrast: 1.4, coverage: 0.2, patch_size: 4}
trail:
  present: true
  width: 4.0
  edge_noise: 0.3
  curviness: 0.035
  material: {class: trail, color: [105, 82, 58], color2: [160, 132, 98], texture: dirt, texture_scale: 1.5, contrast: 1.1}
objects:
  - kind: tree
    density: 1.6
    height: [7, 14]
    radius: [1.8, 3.2]
    clumping: 0.5
    material: {color: [28, 62, 22], color2: [72, 110, 40], texture: leaves, texture_scale: 1.4, contrast: 2.0}
    trunk: {color: [58, 42, 30], color2: [98, 78, 58], texture: bark, texture_scale: 0.8, contrast: 1.2}
  - kind: conifer
    density: 1.0
    height: [8, 16]
    radius: [1.5, 2.8]
    clumping: 0.6
    material: {color: [18, 48, 24], color2: [46, 82, 40], texture: leaves, texture_scale: 1.1, contrast: 2.0}
    trunk: {color: [62, 44, 32], color2: [92, 70, 52], texture: bark, texture_scale: 0.8}
  - kind: bush
    density: 3.0
    height: [0.8, 1.8]
    radius: [0.6, 1.4]
    clumping: 0.7
    path_side: 2.5
    material: {color: [34, 70, 26], color2: [90, 126, 48], texture: leaves, texture_scale: 0.9, contrast: 2.0}
  - kind: log
    density: 0.15
    height: [3, 7]
    radius: [0.18, 0.35]
    material: {color: [70, 54, 40], color2: [120, 98, 74], texture: bark, texture_scale: 1.0}
  - kind: rock
    density: 0.5
    height: [0.5, 1.4]
    radius: [0.5, 1.2]
    clumping: 0.3
    path_side: 3.0
    material: {color: [196, 104, 40], color2: [236, 156, 82], texture: rock, texture_scale: 1.5, contrast: 1.3}
  - kind: cactus
    density: 0.4
    height: [1.5, 3.0]
    radius: [0.4, 0.9]
    clumping: 0.3
    path_side: 3.0
    material: {color: [92, 108, 128], color2: [150, 166, 186], texture: bark, texture_scale: 0.5, contrast: 0.9}
driving:
  mode: trail
  clearance: 0.8
  wander: 0.3
lighting:
  sun_elevation: 50
  sun_azimuth: 120
  ambient: 0.45
  sky_zenith: [95, 145, 210]
  sky_horizon: [185, 205, 225]
  clouds: 0.35
  shadow_strength: 0.55
haze:
  distance: 110
  color: [175, 190, 200]
