# Image branch (PAPER.md): FPN core (Base + ResNet18 stages) + RGB feature head (c_task = width) + Up4.
# The builder passes merge=<the merge op>. ImageNet weights only from a local torchvision resnet18
# state-dict file: backbone.weights=/path/resnet18.pth (nothing is downloaded).
_target_: ragno.models.backbones.ResNet18FPN
name: resnet18_fpn
width: ${net.width}
weights: null
input_scale: 1.0   # images resized by this factor before the FPN core (scale=cpu: 0.5)
