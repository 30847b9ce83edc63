"""trajbench.models"""
