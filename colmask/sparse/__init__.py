"""Stage 2, sparse reconstruction.

COLMAP database with mask filtering, mapping, mask undistortion.
"""
