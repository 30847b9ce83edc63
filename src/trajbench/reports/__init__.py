"""trajbench.reports"""
