"""Ground truth and numpy references shared by the tests and the benchmarks (scfusion_ti.bench):
an analytic box room rendered exactly (analytic_room), dense numpy copies of a map written into and
read back from it (dense_map), and the back-end's map operations redone in numpy on such copies
(references). Nothing in the pipeline imports this package."""
