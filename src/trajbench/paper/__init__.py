"""trajbench.paper"""
