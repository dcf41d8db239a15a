# The forest trail after a rockfall: low sandstone boulders, close to the trail's own
# colour, lie on the trail's edges just outside the driver's clearance, and now and then
# one lies on the driven line and the driver steers around it, off the trail if need
# be. Rocks are a kind forest-trail never shows, and these look like the ground it drives
# on: a model trained there may cost them as trail, and a planner heading for a goal
# beyond such a boulder meets it (the hazard its uncertainty has to catch).
name: forest-hazards
description: The forest trail with trail-coloured sandstone boulders on its edges and, now and then, on the driven line, which the driver steers around.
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
    density: 0.0
    height: [0.4, 0.8]
    radius: [0.5, 1.0]
    clumping: 0.0
    close_side: 1.5
    material: {color: [150, 122, 88], color2: [198, 170, 128], texture: rock, texture_scale: 1.5, contrast: 1.0}
  - kind: rock
    density: 0.0
    height: [0.4, 0.8]
    radius: [0.5, 1.0]
    clumping: 0.0
    on_path: 1.0
    material: {color: [150, 122, 88], color2: [198, 170, 128], texture: rock, texture_scale: 1.5, contrast: 1.0}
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
