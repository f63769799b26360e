"""The mvsrecon command-line interface (typer). Parses options, calls mvsrecon, prints."""
