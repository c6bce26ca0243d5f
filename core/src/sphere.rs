//! Spherical sampling: decoding the per-row tables written by weights-tool.
