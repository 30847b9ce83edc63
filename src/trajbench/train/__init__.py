"""trajbench.train"""
