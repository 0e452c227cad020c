class PrepError(RuntimeError):
    """A problem with the input or the output folder, explained in one message for the user."""


class ShardError(RuntimeError):
    """A shard folder that does not match its index (hash, schema, missing file)."""
