"""Backbone, Gaussian decoder, renderer and heads."""
