"""Composition: configs to components to one LightningModule, and back from checkpoints.

``build`` instantiates the components a composed ``train`` config names (encoder, backbone, fusion,
merge, heads, loss) into the network and its :class:`~ragno.compose.module.RPNModule`;
``plugins`` adds other packages' config directories to Hydra's search path; ``inference`` rebuilds
trained models from checkpoints and runs them over a dataset.
"""
