"""Benchmarks: analytical FLOPs/bytes (flops), hardware ceilings (roofline), model and training speed."""
