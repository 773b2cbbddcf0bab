# online_wiener_msgs/msg/WienerEstimate
#
# Online estimate of a polynomial Wiener model, published by online-wiener on the
# ROS 2 topic /<plant>/wiener_estimate:
#
#   A(q) g(y_i) = B(q) u_i + eps_i,   g(y) = gamma_0 + y + gamma_2 y^2 + ... + gamma_r y^r
#
# The fields are those of the estimate message of the Zenoh/MCAP contract (JSON);
# a number that is not finite is NaN here (null in the JSON message).

builtin_interfaces/Time stamp  # sample time of the last sample included (t of the JSON message)
uint64 seq                     # seq of the last sample included
uint64 n                       # number of samples the estimate includes
string stage                   # estimator stage: warming, ls, iv or ml
uint32 delay                   # input delay nk: B(q) = b_1 q^-nk + ... + b_nb q^-(nk+nb-1)

float64[] a                    # a_1..a_na of A(q^-1), eq. (9)
float64[] b                    # b_1..b_nb of B(q^-1), eq. (10)
float64[] gamma                # gamma_0..gamma_r of g(y), eq. (12); gamma_1 = 1
float64[] se_a                 # standard errors of a
float64[] se_b                 # standard errors of b
float64[] se_gamma             # standard errors of gamma

float64 sigma2                 # estimated variance of eps
float64 error                  # a-priori prediction error of the last sample
uint64 rejected                # samples rejected so far
uint64 projections             # stability projections so far
uint64 resets                  # estimator resets so far

# the online delay search (serve --delay auto LO HI); without it: -1, empty and 0
int32 delay_leader             # the candidate delay with the largest log-likelihood (-1: none yet)
uint32[] delay_candidates      # the candidate delays LO..HI
float64[] delay_loglik         # their log-likelihoods at the last evaluation (NaN: none yet)
uint32[] delay_converged       # the delays whose iterations had converged
uint32 delay_streak            # evaluations the leader beat the reported delay by more than the margin
uint64 delay_switches          # changes of the reported delay
uint64 delay_evaluations       # evaluations made
