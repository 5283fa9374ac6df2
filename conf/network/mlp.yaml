# Q(s, a): an MLP on the state with the action appended (4 + 1 inputs), one output (head=action_input).
hidden: [64]  # hidden layer sizes (the paper: one layer of 64)
activation: relu  # relu | tanh
head: action_input  # action_input: [s, a] -> Q(s, a), one output (the paper's); per_action: s -> Q(s, .), one output per action (actions share no input)
normalize: false  # true: inputs standardised by the dataset's mean/std (action mapped to [-1, 1]), targets divided by max|r|/(1-gamma); the statistics are saved in every checkpoint
average: 1  # the greedy policy (rollouts, evaluation, bootstrapping) uses the mean of the last n fitted Q-networks (Averaged-DQN); 1: the latest only
