"""trajbench.datasets"""
