"""`python -m farsight_data.bench`: see the package docstring."""

from . import main

main()
