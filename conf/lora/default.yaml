# VLM-R1 / PEFT style: every linear of the language model, vision tower and merger frozen.
rank: 16
alpha: 32.0
dropout: 0.0
train_merger: false
