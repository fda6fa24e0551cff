from surgformer.models.transformer import ConfigError, Transformer, check_heads

__all__ = ["ConfigError", "Transformer", "check_heads"]
