"""Stage 5, ``colmask compare``: methods run side by side, their tables, figures and report."""
