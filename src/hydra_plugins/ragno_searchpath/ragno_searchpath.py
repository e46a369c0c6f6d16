"""``RagnoSearchPathPlugin``: ragno plugins' config directories on the search path of ragno's apps.

Only a search path that holds ragno's own configs (``pkg://ragno.conf``: the ``ragno`` commands
and ``initialize_config_module("ragno.conf")``) is changed, so other Hydra apps in the same
environment are left alone. Each plugin's directory is appended after ragno's (built-in choices win
a name clash), in the plugins' name order.
"""

from __future__ import annotations

import warnings

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

#: Provider names on Hydra's search path are ``ragno-plugin-<entry point name>``.
PROVIDER_PREFIX = "ragno-plugin-"


class RagnoSearchPathPlugin(SearchPathPlugin):
    """Append every installed ragno plugin's config directory (``ragno.compose.plugins.discover``)."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        """Append the plugins' directories when ``search_path`` holds ``pkg://ragno.conf``; never raises."""
        # Imported here: Hydra loads this module for every app, ragno's or not.
        from ragno.compose.plugins import RAGNO_CONFIG, PluginWarning, discover

        paths = [e.path for e in search_path.get_path()]
        if RAGNO_CONFIG not in paths:
            return
        try:
            plugins = discover()
        except Exception as e:  # a plugin must not stop every command
            warnings.warn(f"ragno plugins are not loaded: {type(e).__name__}: {e}", PluginWarning, stacklevel=2)
            return
        for plugin in plugins:
            if plugin.config_dir not in paths:
                search_path.append(provider=PROVIDER_PREFIX + plugin.name, path=plugin.config_dir)
                paths.append(plugin.config_dir)
