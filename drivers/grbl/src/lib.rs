//! lamina's `grbl` stage backend (work in progress).
