"""Experiments: what is run and measured beside the live loop — the offline simulation
(``nsblab sim``), one typed trace for offline, live and recorded runs, the metrics, the
comparison of saturation methods, the paper's figures and ``nsblab plot``."""
