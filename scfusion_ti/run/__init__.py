"""`scfusion run`: the loop around the core `SCFusion` object, its run folder and its reports."""
