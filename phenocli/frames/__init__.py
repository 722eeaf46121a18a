"""Frames of a phenotyping bag: cut per plant, sharp, well spread (``pheno extract-frames``)."""

from phenocli.frames.extract import ExtractReport, ExtractSettings, extract_frames, select_frames, sharpness

__all__ = ["ExtractReport", "ExtractSettings", "extract_frames", "select_frames", "sharpness"]
