"""The formation: who listens to whom (topology), what an agent knows of the others and how it
predicts the present from delayed data (information), and the virtual leader V0's reference."""
