"""One module per ``fpl-verify`` sub-command: HELP, configure(parser), run(args) -> int."""
