"""Command-line interface: `hil SUBCOMMAND`, one module per subcommand."""
