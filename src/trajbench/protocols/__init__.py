"""trajbench.protocols"""
