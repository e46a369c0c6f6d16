"""Hydra SearchPathPlugin that adds the config directories of installed ragno plugins.

Hydra imports every module under the ``hydra_plugins`` namespace package (no ``__init__.py`` in
``src/hydra_plugins``: other distributions share it). See ``ragno.compose.plugins`` for the contract.
"""
