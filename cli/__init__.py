"""fusemap's command line: argument parsing and logging set-up only."""
