"""What is not library: the paper's experiments (`experiments/`) and the
real-data benchmark (`bench_real.py`). They live beside the package, in the
source checkout, and use only allsource's public modules; `allsource
experiment ...` and `allsource bench --real / --gnss` run them from a
checkout (allsource/checkout.py finds it)."""
