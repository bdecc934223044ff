"""What is not library: the bench (`bench.py`, its hand-written GTSAM loop
`bench_raw.py`, the input contract's junk streams `contract.py`, the
real-data benchmark `bench_real.py`, all behind `cli.py`) and the paper's
experiments (`experiments/`). They live beside the package, in the source
checkout, and use only allsource's public modules; `allsource bench ...` and
`allsource experiment ...` run `python -m benchmarks.cli` and
`python -m benchmarks.experiments.cli` in the checkout."""
