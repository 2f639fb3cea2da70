"""The figure kinds of ``granular plot`` (one list for the command line and the plotter)."""

FIGURES = ("history", "rdf", "shear", "ladder", "angles", "all")
