"""ragno's Hydra configs, shipped inside the package (``pkg://ragno.conf``)."""
