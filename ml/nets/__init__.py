"""The nets: shared blocks, the localizers and the navigation nets, with their budgets."""
