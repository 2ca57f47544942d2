# @package _global_
# The paper's budget: the env and model groups already hold it.
