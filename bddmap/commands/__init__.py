"""One module per ``bddmap`` subcommand: argument parsing only, then one library call."""
