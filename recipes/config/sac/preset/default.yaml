# @package _global_
# The config's own sizes (CPU, minutes on the built-in env).
