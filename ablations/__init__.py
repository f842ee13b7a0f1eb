"""The paper's ablation study on the embedded synthetic benchmark (sweeps + report)."""
