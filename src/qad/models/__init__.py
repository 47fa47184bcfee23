"""Navigator models: config and presets, encoders, the QAD / dense / shared navigator, save and load."""

from .config import NavigatorConfig, get_config, list_presets
from .layers import MASK_VALUE
from .navigator import Navigator, NavInputs, NavOutputs

__all__ = ["MASK_VALUE", "NavInputs", "NavOutputs", "Navigator", "NavigatorConfig", "get_config", "list_presets"]
