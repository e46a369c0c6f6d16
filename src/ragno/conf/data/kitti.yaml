# KITTI 3D object detection, standard layout:
#   ROOT/{training,testing}/{velodyne,image_2,calib,label_2}, ROOT/ImageSets/{train,val,...}.txt
name: kitti
root: ???              # data.root=/path/to/kitti (required)
camera: image_2
num_layers: 64         # HDL-64E
classes: [Car, Pedestrian, Cyclist]
class_map: {Car: Car, Van: Car, Pedestrian: Pedestrian, Cyclist: Cyclist}   # other types: ignore boxes
layer_method: auto     # order of the points in the scan, elevation fallback when it is lost
splits: {train: train, val: val, test: test}   # ImageSets file names (or paths)
split_arg: split       # the reader argument that a split value goes to
any_split: true        # split= may also be any other ImageSets name (trainval, ...) or a split file path
reader:
  _target_: ragno.data.kitti.KittiReader
  _partial_: true
  root: ${..root}
  camera: ${..camera}
  classes: ${..classes}
  class_map: ${..class_map}
  layer_method: ${..layer_method}
  num_layers: ${..num_layers}
loader:
  batch_size: 4
  val_batch_size: 1
  num_workers: 2
  pin_memory: true
  persistent_workers: false
