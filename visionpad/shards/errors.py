"""The shard format's errors: each one is a single line that names the file or field and what was expected."""


class ShardError(RuntimeError):
    """A shard folder that does not match its index (hash, schema, missing file), or an index that is not one."""


class SplitError(ValueError):
    """A split name that is neither a devkit split nor one of the dataroot's own ``splits.json``."""
