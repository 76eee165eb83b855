# Parameters of the attributed Gaussian map (DESIGN.md section 1), shared by every node
# that reads a map. Units: metres (scene units for the normalised splats).
/**:
  ros__parameters:
    map:
      opacity_min: 0.1          # Gaussians below this opacity are not obstacles [0, 1)
      position_noise_var: 1.0e-4  # sigma_n^2 in Sigma_pos = sigma_n^2 (H + lambda I)^-1 [m^2]
      information_reg: 1.0      # lambda: prior information per Gaussian (> 0)
      prior_position_var: 0.0   # Sigma_pos of a map loaded without information [m^2]
