"""The simulated warehouse: the pymunk world of the paper's test bed, the simulated robot
driver behind the same interface the real drivers implement, and rendering."""
