"""trajbench.cli"""
