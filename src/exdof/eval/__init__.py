"""Evaluation: the paper's two protocols (random pose reaching, object reaching), a parallel,
resumable trial runner, and the report (Tables I and II)."""
