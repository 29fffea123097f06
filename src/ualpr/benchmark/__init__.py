"""The benchmark as one resumable pipeline: generate → train → evaluate → report."""
