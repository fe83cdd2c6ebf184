# gidseg label schema: Semantic3D (Hackel et al., 2017), 8 classes; 0 = unlabeled points, ignored.
# Layout as semantic-kitti-api's YAML; colours are bgr.
name: semantic3d
labels:
  0: "unlabeled"
  1: "man-made terrain"
  2: "natural terrain"
  3: "high vegetation"
  4: "low vegetation"
  5: "buildings"
  6: "hard scape"
  7: "scanning artefacts"
  8: "cars"
color_map: # bgr
  0: [0, 0, 0]
  1: [255, 0, 255]
  2: [80, 240, 150]
  3: [0, 175, 0]
  4: [0, 240, 150]
  5: [0, 200, 255]
  6: [150, 240, 255]
  7: [50, 50, 255]
  8: [245, 150, 100]
learning_map: {0: 0, 1: 1, 2: 2, 3: 3, 4: 4, 5: 5, 6: 6, 7: 7, 8: 8}
learning_map_inv: {0: 0, 1: 1, 2: 2, 3: 3, 4: 4, 5: 5, 6: 6, 7: 7, 8: 8}
learning_ignore: {0: true, 1: false, 2: false, 3: false, 4: false, 5: false, 6: false, 7: false, 8: false}
