"""One module per ``pm3opt`` command; see :mod:`pm3opt.cli`."""
