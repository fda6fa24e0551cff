"""The two errors a user can fix without reading a traceback (the entry point turns them into one line and
exit 2): a configuration that cannot be built, and data that cannot be read (surgformer.data.jigsaws)."""


class ConfigError(ValueError):
    """A configuration that cannot be built; raised before anything trains."""
