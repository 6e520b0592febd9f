"""Units: ronaf is SI inside; these are the factors the edges (command line, files, reports) convert by."""

MM = 1e-3  # m per millimetre
