# Ego mask of the TRADR tracked robot (ctu-vras/monoforce data sample "tradr", 2022; the
# six cameras of ../shared/data/monoforce-tradr-2022): the robot's body, tracks, flippers,
# cables and mounts in each camera. Drawn by hand on the recorded (distorted) 1232x1616
# images; a pixel is masked when its centre lies inside a polygon (vstrong.logs.egomask).
robot: TRADR (monoforce-tradr-2022)
coordinates: source
cameras:
  front:
    size: [1232, 1616]
    polygons:
      # the front of the body across the bottom
      - [[0, 1616], [0, 1540], [40, 1497], [140, 1486], [1100, 1484], [1180, 1494],
         [1232, 1545], [1232, 1616]]
      # the housing above the lens
      - [[345, 0], [380, 45], [440, 74], [720, 74], [785, 45], [815, 0]]
  left:
    size: [1232, 1616]
    polygons:
      # the left front flipper and the blue body
      - [[110, 1090], [130, 1000], [150, 945], [300, 935], [360, 1000], [460, 1110],
         [560, 1200], [660, 1280], [780, 1380], [960, 1352], [1100, 1376], [1232, 1480],
         [1232, 1616], [60, 1616], [300, 1530], [280, 1480], [240, 1380], [200, 1280],
         [150, 1180]]
  right:
    size: [1232, 1616]
    polygons:
      # the mast and body at the left, down to the bottom
      - [[0, 0], [200, 0], [195, 300], [190, 640], [240, 680], [420, 690], [590, 700],
         [618, 740], [614, 1100], [604, 1250], [565, 1350], [545, 1616], [0, 1616]]
      # the right front flipper and the body under it
      - [[520, 1616], [560, 1350], [600, 1240], [760, 1080], [920, 940], [1000, 930],
         [1080, 1000], [1100, 1060], [1060, 1200], [1000, 1340], [940, 1470], [900, 1530],
         [1000, 1500], [1232, 1480], [1232, 1616]]
  rear_left:
    size: [1232, 1616]
    polygons:
      # the body, cables, antenna and the left rear flipper
      - [[0, 1616], [0, 1000], [160, 1090], [170, 480], [240, 480], [240, 1080],
         [380, 1070], [560, 1080], [700, 1130], [800, 1060], [960, 960], [1060, 960],
         [1160, 1020], [1232, 1030], [1232, 1616]]
      # the rail at the upper left
      - [[0, 460], [180, 520], [180, 760], [0, 760]]
      - [[0, 40], [40, 80], [40, 160], [0, 180]]
  rear_right:
    size: [1232, 1616]
    polygons:
      # the mast and cables at the right
      - [[1010, 200], [1020, 80], [1100, 40], [1232, 20], [1232, 1616], [1100, 1616],
         [1100, 1000], [1000, 880], [920, 740], [880, 520], [1100, 500], [1100, 220]]
      # the body, cables and the right rear flipper at the bottom
      - [[0, 1616], [0, 1200], [80, 1060], [140, 920], [300, 960], [360, 1040],
         [500, 1180], [740, 1160], [760, 980], [900, 940], [1000, 1040], [1100, 1100],
         [1100, 1616]]
  up:
    size: [1232, 1616]
    polygons:
      # the flipper wheel at the left and the body at the bottom
      - [[0, 740], [100, 790], [180, 880], [220, 1000], [230, 1100], [200, 1220],
         [150, 1330], [80, 1400], [160, 1440], [180, 1500], [200, 1560], [520, 1560],
         [520, 1616], [0, 1616]]
