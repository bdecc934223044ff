"""The paper's experiments (section V) on the simulator, as library calls;
`experiments.cli` exposes them as `allsource experiment scenario1|scenario2`."""
