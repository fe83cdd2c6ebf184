# gidseg label schema: the six SemanticKITTI categories that GIDSeg (Yin et al., RA-L 2021) trains on.
# Same layout as semantic-kitti-api's semantic-kitti.yaml (raw labels and colours copied from it, MIT,
# see LICENSE.semantic-kitti-api.MIT); class_names / class_colors are gidseg's additions.
name: semantic-kitti-6
labels: 
  0 : "unlabeled"
  1 : "outlier"
  10: "car"
  11: "bicycle"
  13: "bus"
  15: "motorcycle"
  16: "on-rails"
  18: "truck"
  20: "other-vehicle"
  30: "person"
  31: "bicyclist"
  32: "motorcyclist"
  40: "road"
  44: "parking"
  48: "sidewalk"
  49: "other-ground"
  50: "building"
  51: "fence"
  52: "other-structure"
  60: "lane-marking"
  70: "vegetation"
  71: "trunk"
  72: "terrain"
  80: "pole"
  81: "traffic-sign"
  99: "other-object"
  252: "moving-car"
  253: "moving-bicyclist"
  254: "moving-person"
  255: "moving-motorcyclist"
  256: "moving-on-rails"
  257: "moving-bus"
  258: "moving-truck"
  259: "moving-other-vehicle"
color_map: # bgr
  0 : [0, 0, 0]
  1 : [0, 0, 255]
  10: [245, 150, 100]
  11: [245, 230, 100]
  13: [250, 80, 100]
  15: [150, 60, 30]
  16: [255, 0, 0]
  18: [180, 30, 80]
  20: [255, 0, 0]
  30: [30, 30, 255]
  31: [200, 40, 255]
  32: [90, 30, 150]
  40: [255, 0, 255]
  44: [255, 150, 255]
  48: [75, 0, 75]
  49: [75, 0, 175]
  50: [0, 200, 255]
  51: [50, 120, 255]
  52: [0, 150, 255]
  60: [170, 255, 150]
  70: [0, 175, 0]
  71: [0, 60, 135]
  72: [80, 240, 150]
  80: [150, 240, 255]
  81: [0, 0, 255]
  99: [255, 255, 50]
  252: [245, 150, 100]
  256: [255, 0, 0]
  253: [200, 40, 255]
  254: [30, 30, 255]
  255: [90, 30, 150]
  257: [250, 80, 100]
  258: [180, 30, 80]
  259: [255, 0, 0]
learning_map:
  0 : 0     # "unlabeled" -> ignored
  1 : 0     # "outlier" -> ignored
  10: 3     # "car" -> vehicle
  11: 3     # "bicycle" -> vehicle
  13: 3     # "bus" -> vehicle
  15: 3     # "motorcycle" -> vehicle
  16: 3     # "on-rails" -> vehicle
  18: 3     # "truck" -> vehicle
  20: 3     # "other-vehicle" -> vehicle
  30: 5     # "person" -> human
  31: 5     # "bicyclist" -> human
  32: 5     # "motorcyclist" -> human
  40: 1     # "road" -> ground
  44: 1     # "parking" -> ground
  48: 1     # "sidewalk" -> ground
  49: 1     # "other-ground" -> ground
  50: 2     # "building" -> structure
  51: 6     # "fence" -> object
  52: 2     # "other-structure" -> structure
  60: 1     # "lane-marking" -> ground
  70: 4     # "vegetation" -> nature
  71: 4     # "trunk" -> nature
  72: 4     # "terrain" -> nature
  80: 6     # "pole" -> object
  81: 6     # "traffic-sign" -> object
  99: 6     # "other-object" -> object
  252: 3    # "moving-car" -> vehicle
  253: 5    # "moving-bicyclist" -> human
  254: 5    # "moving-person" -> human
  255: 5    # "moving-motorcyclist" -> human
  256: 3    # "moving-on-rails" -> vehicle
  257: 3    # "moving-bus" -> vehicle
  258: 3    # "moving-truck" -> vehicle
  259: 3    # "moving-other-vehicle" -> vehicle
learning_map_inv: # the raw id a predicted class is written as
  0: 0      # ignored
  1: 40     # ground -> road
  2: 50     # structure -> building
  3: 10     # vehicle -> car
  4: 70     # nature -> vegetation
  5: 30     # human -> person
  6: 80     # object -> pole
learning_ignore:
  0: true
  1: false
  2: false
  3: false
  4: false
  5: false
  6: false
class_names:
  1: "ground"
  2: "structure"
  3: "vehicle"
  4: "nature"
  5: "human"
  6: "object"
class_colors: # bgr
  1: [255, 0, 255]
  2: [0, 200, 255]
  3: [245, 150, 100]
  4: [0, 175, 0]
  5: [30, 30, 255]
  6: [150, 240, 255]
