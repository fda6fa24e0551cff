# No logger: metrics.json, plots and checkpoints are still written.
{}
