"""The ``visionpad`` command line: one module per subcommand."""

# the words of the subcommand being run, as typed (set by main.parse; data-efficiency --plan repeats them)
INVOCATION: dict = {"argv": []}
