# One classification head's answer for one query.

# The most likely class: classes[i] for the largest probabilities[i].
string label
# The head's classes, in the index order of its logits (threedoi_ros.heads).
string[] classes
# Softmax of the head's logits, in the order of `classes`; they sum to 1.
float32[] probabilities
