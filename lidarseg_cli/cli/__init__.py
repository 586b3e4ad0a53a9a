"""The ``lidarseg`` command line: one module per subcommand."""
