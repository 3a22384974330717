"""Evaluation and diagnosis (imported as ``vio_eval``): trajectory metrics, error against
speed, td reports, plots, fixed-vs-online comparison, sweeps and the missing-effect
diagnosis. Core math on plain arrays; plotting and files in separate modules."""
