"""The benchmark report: the paper's tables (Markdown, LaTeX, CSV), figures (PNG) and HTML."""
