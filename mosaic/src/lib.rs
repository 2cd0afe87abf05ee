//! Stitched mosaics of scan tiles (work in progress).
