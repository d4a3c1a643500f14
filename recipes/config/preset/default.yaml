# @package _global_
# The embedded default: sizes that learn the factored reaching task on 2 CPU cores in minutes.
