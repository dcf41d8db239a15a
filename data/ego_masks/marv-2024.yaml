# Ego mask of the MARV tracked robot (ctu-vras/monoforce data sample "marv", 2024; the
# four cameras of ../shared/data/monoforce-marv-2024): the tracks in view. Front: the
# left track along the left edge; rear: both tracks in the bottom corners; left and
# right: no part of the robot is in view (the dark blur in the right camera's upper
# middle is vegetation against the lens, not the robot). Drawn on the recorded 1920x1200
# images (vstrong.logs.egomask).
robot: MARV (monoforce-marv-2024)
coordinates: source
cameras:
  front:
    size: [1920, 1200]
    polygons:
      - [[0, 330], [30, 370], [55, 480], [64, 620], [60, 760], [50, 880], [32, 980],
         [0, 1025]]
  left:
    size: [1920, 1200]
    polygons: []
  right:
    size: [1920, 1200]
    polygons: []
  rear:
    size: [1920, 1200]
    polygons:
      - [[0, 715], [60, 705], [150, 725], [205, 760], [230, 850], [240, 1000],
         [235, 1200], [0, 1200]]
      - [[1920, 595], [1860, 605], [1790, 655], [1758, 760], [1748, 900], [1748, 1100],
         [1758, 1200], [1920, 1200]]
