"""DexFuture: hierarchical future-state visuomotor targeting for bimanual dexterous tool use."""
__version__ = "0.1.0"
