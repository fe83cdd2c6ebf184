# gidseg label schema: ASPRS LAS classification codes (LAS 1.4 R15, table 17).
# Trained and evaluated: ground, low/medium/high vegetation, building, water, bridge deck.
# Ignored (neither trained nor scored, but named in `gidseg info`): 0 never classified, 1 unclassified,
# 7 low noise, 18 high noise, the standard classes not trained here (8, 10-16, 19-22), and every
# reserved (23-63) or user-defined (64-255) code (`unknown_raw: ignore`).
# Layout as semantic-kitti-api's YAML; colours are bgr.
name: asprs
unknown_raw: ignore
labels:
  0: "never-classified"
  1: "unclassified"
  2: "ground"
  3: "low-vegetation"
  4: "medium-vegetation"
  5: "high-vegetation"
  6: "building"
  7: "low-noise"
  8: "model-key-point"
  9: "water"
  10: "rail"
  11: "road-surface"
  12: "overlap"
  13: "wire-guard"
  14: "wire-conductor"
  15: "transmission-tower"
  16: "wire-connector"
  17: "bridge-deck"
  18: "high-noise"
  19: "overhead-structure"
  20: "ignored-ground"
  21: "snow"
  22: "temporal-exclusion"
color_map: # bgr
  0: [0, 0, 0]
  1: [128, 128, 128]
  2: [60, 110, 140]
  3: [80, 240, 150]
  4: [0, 200, 60]
  5: [0, 120, 0]
  6: [0, 80, 220]
  7: [0, 0, 255]
  8: [255, 255, 0]
  9: [255, 80, 0]
  10: [100, 100, 100]
  11: [255, 0, 255]
  12: [200, 200, 200]
  13: [0, 255, 255]
  14: [0, 220, 255]
  15: [50, 50, 150]
  16: [0, 180, 255]
  17: [150, 240, 255]
  18: [0, 0, 200]
  19: [120, 120, 200]
  20: [60, 90, 110]
  21: [255, 255, 255]
  22: [90, 90, 90]
learning_map: {0: 0, 1: 0, 2: 1, 3: 2, 4: 3, 5: 4, 6: 5, 7: 0, 8: 0, 9: 6, 10: 0, 11: 0, 12: 0, 13: 0, 14: 0, 15: 0, 16: 0, 17: 7, 18: 0, 19: 0, 20: 0, 21: 0, 22: 0}
learning_map_inv: {0: 1, 1: 2, 2: 3, 3: 4, 4: 5, 5: 6, 6: 9, 7: 17}
learning_ignore: {0: true, 1: false, 2: false, 3: false, 4: false, 5: false, 6: false, 7: false}
