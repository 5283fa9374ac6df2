# Q(s, a): an MLP on the state with the action appended (4 + 1 inputs), one output.
hidden: [64]  # hidden layer sizes (the paper: one layer of 64)
activation: relu  # relu | tanh
