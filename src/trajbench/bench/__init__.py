"""trajbench.bench"""
