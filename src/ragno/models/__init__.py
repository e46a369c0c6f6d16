"""R-AGNO-RPN as composable components: backbone, encoder, fusion, merge, heads, loss, decode.

Every module returns raw tensors; ``RAGNORPN`` maps a ``Batch`` to an ``RPNOutput`` (heatmap logits
and regression maps), ``RPNLoss`` turns it and the batch's targets into a ``LossOutput`` and
``decode`` into ``Proposals``.
"""

from ragno.models.backbones import ResNet18FPN, imagenet_state_dict, load_imagenet_weights
from ragno.models.decode import Proposals, decode, local_maxima
from ragno.models.encoders import NDTEncoder, NoEncoder, ndt_inputs
from ragno.models.fpn import BasicBlock, FPNCore, FPNHead
from ragno.models.fusion import BEVBranch, ConcatFusion, LateFusion, NoFusion
from ragno.models.heads import ClassificationHead, RegressionHead, prior_bias
from ragno.models.losses import LossOutput, RPNLoss, focal_loss, regression_loss
from ragno.models.merge import MERGE_OPS, Merge, merge_max, merge_softmax
from ragno.models.mlp import VoxelMLP
from ragno.models.rpn import RAGNORPN, RPNOutput, build_rpn, check_combination, resolve_modality
from ragno.models.sampling import sample_image_features
from ragno.models.scatter import scatter_to_bev

__all__ = [
    "BEVBranch",
    "BasicBlock",
    "ClassificationHead",
    "ConcatFusion",
    "FPNCore",
    "FPNHead",
    "LateFusion",
    "LossOutput",
    "MERGE_OPS",
    "Merge",
    "NDTEncoder",
    "NoEncoder",
    "NoFusion",
    "Proposals",
    "RAGNORPN",
    "RPNLoss",
    "RPNOutput",
    "RegressionHead",
    "ResNet18FPN",
    "VoxelMLP",
    "build_rpn",
    "check_combination",
    "decode",
    "focal_loss",
    "imagenet_state_dict",
    "load_imagenet_weights",
    "local_maxima",
    "merge_max",
    "merge_softmax",
    "ndt_inputs",
    "prior_bias",
    "regression_loss",
    "resolve_modality",
    "sample_image_features",
    "scatter_to_bev",
]
