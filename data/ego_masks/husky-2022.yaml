# Ego mask of the Clearpath Husky (ctu-vras/monoforce data sample "husky", 2022; the four
# cameras of ../shared/data/monoforce-husky-2022). The cameras look out over the body:
# only the yellow body's corners (blurred, at the bottom corners) are in view, under 1 %
# of any image. The long shadow in the right camera is on the ground, not the body, and
# is not masked. Drawn on the recorded 1920x1200 images (vstrong.logs.egomask).
robot: Clearpath Husky (monoforce-husky-2022)
coordinates: source
cameras:
  front:
    size: [1920, 1200]
    polygons:
      - [[1868, 1200], [1882, 1110], [1902, 1062], [1920, 1048], [1920, 1200]]
  left:
    size: [1920, 1200]
    polygons:
      - [[0, 1105], [35, 1118], [72, 1160], [88, 1200], [0, 1200]]
      - [[1875, 1200], [1893, 1140], [1920, 1088], [1920, 1200]]
  right:
    size: [1920, 1200]
    polygons: []
  rear:
    size: [1920, 1200]
    polygons:
      - [[0, 1095], [40, 1120], [62, 1200], [0, 1200]]
      - [[1880, 1200], [1898, 1130], [1920, 1100], [1920, 1200]]
