"""The console: the `lunarfleet` command (`cli.py`) and one module per operator command."""
