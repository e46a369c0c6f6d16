# The second stage (ragno.models.refine, ragno.models.two_stage): for each of the RPN's top-K proposals, a
# PointNet over the points inside its square enlarged by `margin`, with the RPN's finest BEV map at its centre,
# predicts an oriented 3D box (x, y, z, l, w, h, yaw) and a confidence that follows the box's 3D IoU.
#   ragno train model=3d_all refine=points                                  (jointly with the RPN)
#   ragno train model=3d_all refine=points init=RUN_DIR freeze=[rpn]        (on a trained RPN, frozen)
name: points
_target_: ragno.models.refine.PointRefiner
num_points: 128     # points per proposal (a random draw of those inside in training, a fixed one in evaluation)
margin: 1.5         # the square is enlarged by this ratio of its side
width: 64           # the point MLP's width
heading_bins: 12    # bins of the heading axis over [0, 180 deg); a direction logit says which way it faces
context: true       # the RPN's finest BEV map sampled at each proposal's centre joins the pooled points
jitter: 4           # training RoIs per ground-truth box: noisy squares around it (PointRCNN's RoI augmentation)
fg_iou: 0.3         # a proposal whose square overlaps a box's square (side = its diagonal) this much learns its box
weight: 1.0         # the stage's loss in the total: rpn loss + weight x stage loss
mean_boxes: null    # per class [l, w, h, z] in the LiDAR frame; null = ragno.models.refine.MEAN_BOXES
