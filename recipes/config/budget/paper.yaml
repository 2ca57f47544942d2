# @package _global_
# The paper's budget: the generated env and model options already hold it.
