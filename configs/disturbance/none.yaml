name: none
d: 0.0
