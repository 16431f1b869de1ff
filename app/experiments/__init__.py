"""The experiments around the product: simulated trials, Table I, the benchmark, figures, the printed demo."""
