"""Benchmarks: side-by-side measurements, the learning benchmark and the robustness probe; each file a script
(``python benchmarks/<name>.py --help``) whose siblings import it as ``benchmarks.<name>``."""
