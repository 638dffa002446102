"""Command-line sub-commands, one module each (see yonosplat.cli)."""
