"""`python -m fgloc.cli`, as before the command line became a package: the fgloc command."""

from fgloc.cli.main import console

console()
