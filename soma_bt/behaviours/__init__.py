"""The soma_bt behaviour-tree leaves (py_trees, typed ports) and the node registry.

- `context`: the TaskContext every leaf is built with (cell, parameters, counters, sinks).
- `blackboard`: the keys the shipped trees use and the shared port declarations.
- `actions`: Capture, Perceive, PlanScatter, ExecuteScatter, PickNearestIsolated, PlanPush,
  PlanTiltedPush, PlanPushOffUnseen, PlanPushFromHidden, ExecutePush, MoveHome.
- `conditions`: AllPicked, AnyByHidden, AnyCluster, AllIsolated, AnyIsolated, AnyOnUnseen,
  AnyTilted, AnyUncovered, NoneMissing, NoneGivenUp, PickedSinceLook, TableClear.
- `control`: the BehaviorTree.CPP control nodes py_trees' XML parser lacks.
- `parameters`: node parameters from XML attributes: conversion and least values.
- `registry`: tag -> node for the parser, and node descriptions for the validator.
"""
