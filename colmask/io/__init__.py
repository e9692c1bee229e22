"""Every file format colmask reads or writes.

masks, depth maps, COLMAP/OpenMVS/APD files, PLY, exports.
"""
