"""The jobs the commands run, one module each; the CLI only parses options and prints."""
