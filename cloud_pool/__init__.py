"""Cloud worker pool: UDP front, bind table, DDPC workers and their numerics."""
