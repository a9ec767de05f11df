"""flatfield companion service: estimator, SE(3) control, supervisor and I/O shell."""
