"""soma"""
