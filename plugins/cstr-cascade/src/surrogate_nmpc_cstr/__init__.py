"""A cascade of stirred tanks as a surrogate_nmpc plant (third-party plugin example)."""
