"""One module per ``twinsync`` subcommand."""
