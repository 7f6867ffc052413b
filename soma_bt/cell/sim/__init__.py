"""cell/sim"""
