description: An example method of one's own (tests/benchmark/example_method/entropy.py).
method: standard+entropy
module: entropy.py
options: {k: 10, temperature: 0.02}
