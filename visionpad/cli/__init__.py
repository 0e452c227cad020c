"""The ``visionpad`` command line: one module per subcommand."""
