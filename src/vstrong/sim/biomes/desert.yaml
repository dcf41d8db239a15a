# On- and off-trail desert driving among rocks, shrubs, cacti and Joshua trees (after the
# Mojave site). The driver prefers the jeep track but leaves it to cut corners.
name: desert
description: Sandy desert flat with a jeep track, rocks, creosote shrubs, cacti and Joshua trees.
view_distance: 80
terrain:
  resolution: 0.5
  relief:
    - {wavelength: 120, amplitude: 2.5}
    - {wavelength: 30, amplitude: 0.5}
    - {wavelength: 8, amplitude: 0.1}
ground:
  base: {class: sand, color: [176, 146, 104], color2: [226, 200, 156], texture: sand, texture_scale: 2.5, contrast: 1.0}
  layers:
    - {name: desert_pavement, class: gravel, color: [128, 108, 86], color2: [196, 172, 140], texture: gravel, texture_scale: 1.2, contrast: 1.2, coverage: 0.3, patch_size: 10}
    - {name: dry_grass, class: low_vegetation, color: [150, 136, 88], color2: [204, 188, 128], texture: grass, texture_scale: 1.0, contrast: 1.3, coverage: 0.12, patch_size: 3}
trail:
  present: true
  width: 5.0
  edge_noise: 0.35
  curviness: 0.025
  material: {class: trail, color: [150, 120, 88], color2: [200, 172, 132], texture: dirt, texture_scale: 2.0, contrast: 1.0}
objects:
  - kind: rock
    density: 1.2
    height: [0.4, 1.6]
    radius: [0.5, 1.6]
    clumping: 0.6
    path_side: 0.8
    material: {color: [96, 80, 70], color2: [168, 146, 126], texture: rock, texture_scale: 1.5, contrast: 1.3}
  - kind: bush
    density: 2.0
    height: [0.6, 1.3]
    radius: [0.5, 1.1]
    clumping: 0.3
    path_side: 1.5
    material: {color: [62, 72, 36], color2: [122, 128, 70], texture: leaves, texture_scale: 0.9, contrast: 2.0}
  - kind: cactus
    density: 0.4
    height: [1.5, 3.5]
    radius: [0.5, 1.0]
    clumping: 0.4
    material: {color: [48, 88, 58], color2: [104, 146, 100], texture: bark, texture_scale: 0.5, contrast: 0.9}
  - kind: joshua_tree
    density: 0.35
    height: [3.5, 7.0]
    radius: [1.2, 2.5]
    clumping: 0.5
    material: {color: [58, 78, 40], color2: [120, 140, 70], texture: leaves, texture_scale: 0.7, contrast: 2.0}
    trunk: {color: [82, 70, 58], color2: [138, 120, 100], texture: bark, texture_scale: 0.6, contrast: 1.2}
driving:
  mode: off_trail
  clearance: 1.0
  trail_preference: 0.6
lighting:
  sun_elevation: 60
  sun_azimuth: 200
  sun_intensity: 1.1
  ambient: 0.4
  sky_zenith: [70, 125, 205]
  sky_horizon: [200, 210, 220]
  clouds: 0.1
  shadow_strength: 0.65
haze:
  distance: 160
  color: [215, 205, 190]
