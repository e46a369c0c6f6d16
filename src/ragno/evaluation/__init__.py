"""Evaluation: the paper's BEV AP of squares (``metrics``), KITTI's rotated-box BEV AP
(``kitti_bev``), other detectors' result folders (``results``), result files written by
``ragno predict`` (``export``) and the object-by-object diagnosis (``diagnostics``)."""
