"""`python -m fgloc`: the fgloc command."""

from fgloc.cli.main import console

console()
