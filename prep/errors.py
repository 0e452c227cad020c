class PrepError(RuntimeError):
    """A problem with the input or the output folder, explained in one message for the user."""
