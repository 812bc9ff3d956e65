"""Which solver options a configuration may pass through unchanged (the `options` table of an Ipopt
backend), and why the rest are refused: the one allowlist, checked before anything is probed or built.

An option given there reaches the solver as written, and some of Ipopt's name a file or a library:
`hsllib` and `pardisolib` are loaded with dlopen (their constructors run in this process),
`output_file` is truncated and written, `option_file_name` is read. So only the names below pass:
each takes a number or one of a fixed set of words, and none names a file or loads code. The library
sets the two file options itself (`IpoptConfig.ipopt_options`): no options file is read (not even an
`ipopt.opt` in the working folder), and the log that `file_print_level` asks for goes to
`IPOPT_LOG` in the run folder. tests/test_solver_option_safety.py holds the list against the
installed Ipopts' own.
"""

from __future__ import annotations

import math
import re

#: Ipopt's options that name a file or a library, and why each is refused
IPOPT_REFUSED = {
    "hsllib": "it names a shared library that Ipopt loads (dlopen), running its code; "
    "HSL's solvers are used through linear_solver from the system's libhsl",
    "pardisolib": "it names a shared library that Ipopt loads (dlopen), running its code",
    "output_file": "it names a file that Ipopt truncates and writes; set file_print_level "
    "and the log goes to ipopt.log in the run folder",
    "file_append": "it says how Ipopt writes output_file, which the library names",
    "option_file_name": "it names an options file that Ipopt reads; the library sets it so that none is read",
}

#: the log file that `file_print_level` asks for, in the run folder
IPOPT_LOG = "ipopt.log"

#: Ipopt's word for "read no options file" (not even ./ipopt.opt), given to every Ipopt the library
#: makes: a run's, an option probe's and the version probe's
NO_OPTIONS_FILE = {"option_file_name": ""}


def _names(*groups: str) -> frozenset[str]:
    return frozenset(" ".join(groups).split())


#: Ipopt's options (3.14, grouped as its documentation groups them) that pass through: numbers, and
#: choices among fixed words. Where a choice loads a library, it is one of the system's under its
#: default name (linear_solver ma27..ma97 and pardiso, linear_system_scaling mc19,
#: nlp_scaling_method equilibration-based load libhsl or libpardiso), never a path of the user's.
IPOPT_PASSED = _names(
    # termination
    "tol s_max max_iter max_wall_time max_cpu_time dual_inf_tol constr_viol_tol compl_inf_tol",
    "acceptable_tol acceptable_iter acceptable_dual_inf_tol acceptable_constr_viol_tol",
    "acceptable_compl_inf_tol acceptable_obj_change_tol diverging_iterates_tol mu_target",
    # output: to the console; file_print_level is the level of the library's IPOPT_LOG; sb: no banner
    "print_level file_print_level print_user_options print_options_documentation sb",
    "print_timing_statistics print_options_mode print_advanced_options print_info_string",
    "inf_pr_output print_frequency_iter print_frequency_time",
    # the NLP and its scaling
    "nlp_lower_bound_inf nlp_upper_bound_inf fixed_variable_treatment dependency_detector",
    "dependency_detection_with_rhs num_linear_variables jacobian_approximation gradient_approximation",
    "findiff_perturbation kappa_d bound_relax_factor honor_original_bounds check_derivatives_for_naninf",
    "grad_f_constant jac_c_constant jac_d_constant hessian_constant",
    "nlp_scaling_method obj_scaling_factor nlp_scaling_max_gradient nlp_scaling_obj_target_gradient",
    "nlp_scaling_constr_target_gradient nlp_scaling_min_value",
    # initialization and warm start
    "bound_push bound_frac slack_bound_push slack_bound_frac constr_mult_init_max bound_mult_init_val",
    "bound_mult_init_method least_square_init_primal least_square_init_duals",
    "warm_start_init_point warm_start_same_structure warm_start_bound_push warm_start_bound_frac",
    "warm_start_slack_bound_push warm_start_slack_bound_frac warm_start_mult_bound_push",
    "warm_start_mult_init_max warm_start_entire_iterate warm_start_target_mu",
    "replace_bounds skip_finalize_solution_call timing_statistics",
    # barrier parameter
    "mu_max_fact mu_max mu_min adaptive_mu_globalization adaptive_mu_kkterror_red_iters",
    "adaptive_mu_kkterror_red_fact filter_margin_fact filter_max_margin adaptive_mu_monotone_init_factor",
    "adaptive_mu_kkt_norm_type mu_strategy mu_oracle fixed_mu_oracle mu_init barrier_tol_factor",
    "mu_linear_decrease_factor mu_superlinear_decrease_power tau_min sigma_max sigma_min",
    "quality_function_norm_type quality_function_centrality quality_function_max_section_steps",
    "quality_function_section_sigma_tol quality_function_section_qf_tol",
    # line search
    "line_search_method alpha_red_factor accept_every_trial_step accept_after_max_steps alpha_for_y",
    "alpha_for_y_tol tiny_step_tol tiny_step_y_tol watchdog_shortened_iter_trigger",
    "watchdog_trial_iter_max theta_max_fact theta_min_fact eta_phi delta s_phi s_theta gamma_phi",
    "gamma_theta alpha_min_frac max_soc kappa_soc obj_max_inc max_filter_resets filter_reset_trigger",
    "corrector_type skip_corr_if_neg_curv skip_corr_in_monotone_mode corrector_compl_avrg_red_fact",
    "soc_method nu_init nu_inc rho kappa_sigma recalc_y recalc_y_feas_tol slack_move",
    # linear solver (hsllib and pardisolib refused above)
    "linear_solver linear_system_scaling linear_scaling_on_demand",
    # step calculation
    "mehrotra_algorithm fast_step_computation min_refinement_steps max_refinement_steps",
    "residual_ratio_max residual_ratio_singular residual_improvement_factor neg_curv_test_tol",
    "neg_curv_test_reg max_hessian_perturbation min_hessian_perturbation perturb_inc_fact_first",
    "perturb_inc_fact perturb_dec_fact first_hessian_perturbation jacobian_regularization_value",
    "jacobian_regularization_exponent perturb_always_cd",
    # restoration phase
    "expect_infeasible_problem expect_infeasible_problem_ctol expect_infeasible_problem_ytol",
    "start_with_resto soft_resto_pderror_reduction_factor max_soft_resto_iters",
    "required_infeasibility_reduction max_resto_iter resto_penalty_parameter resto_proximity_weight",
    "bound_mult_reset_threshold constr_mult_reset_threshold resto_failure_feasibility_threshold",
    # Hessian approximation and the derivative checker (it prints to the console)
    "limited_memory_aug_solver limited_memory_max_history limited_memory_update_type",
    "limited_memory_initialization limited_memory_init_val limited_memory_init_val_max",
    "limited_memory_init_val_min limited_memory_max_skipping hessian_approximation",
    "hessian_approximation_space",
    "derivative_test derivative_test_first_index derivative_test_perturbation derivative_test_tol",
    "derivative_test_print_all point_perturbation_radius",
    # the linear solvers' own settings (ma77_file_size is the size of MA77's files, not a name)
    "ma27_print_level ma27_pivtol ma27_pivtolmax ma27_liw_init_factor ma27_la_init_factor",
    "ma27_meminc_factor ma27_skip_inertia_check ma27_ignore_singularity",
    "ma57_print_level ma57_pivtol ma57_pivtolmax ma57_pre_alloc ma57_pivot_order ma57_automatic_scaling",
    "ma57_block_size ma57_node_amalgamation ma57_small_pivot_flag",
    "ma77_print_level ma77_buffer_lpage ma77_buffer_npage ma77_file_size ma77_maxstore ma77_nemin",
    "ma77_small ma77_static ma77_u ma77_umax ma77_order",
    "ma86_print_level ma86_nemin ma86_small ma86_static ma86_u ma86_umax ma86_scaling ma86_order",
    "ma97_print_level ma97_nemin ma97_small ma97_u ma97_umax ma97_scaling ma97_scaling1 ma97_switch1",
    "ma97_scaling2 ma97_switch2 ma97_scaling3 ma97_switch3 ma97_order ma97_solve_blas3",
    "pardiso_matching_strategy pardiso_msglvl pardiso_skip_inertia_check",
    "pardiso_max_iterative_refinement_steps pardiso_order pardiso_max_iter pardiso_iter_relative_tol",
    "pardiso_iter_coarse_size pardiso_iter_max_levels pardiso_iter_dropping_factor",
    "pardiso_iter_dropping_schur pardiso_iter_max_row_fill pardiso_iter_inverse_norm_factor",
    "pardiso_iterative pardiso_max_droptol_corrections",
    "spral_cpu_block_size spral_gpu_perf_coeff spral_ignore_numa spral_max_load_inbalance",
    "spral_min_gpu_work spral_nemin spral_order spral_pivot_method spral_print_level spral_scaling",
    "spral_scaling_1 spral_scaling_2 spral_scaling_3 spral_switch_1 spral_switch_2 spral_switch_3",
    "spral_small spral_small_subtree_threshold spral_u spral_umax spral_use_gpu",
    "mumps_print_level mumps_pivtol mumps_pivtolmax mumps_mem_percent mumps_permuting_scaling",
    "mumps_pivot_order mumps_scaling mumps_dep_tol",
)

#: ripopt's own options (`ripopt --help`, 0.8) beyond Ipopt's names: none names a file
RIPOPT_PASSED = _names(
    "auxiliary_tol kappa mu_allow_increase least_squares_mult_init constraint_slack_barrier",
    "detect_linear_constraints restoration_max_iter disable_nlp_restoration sparse_threshold",
    "mehrotra_pc gondzio_mcc_max enable_preprocessing enable_auxiliary_preprocessing",
    "enable_aggressive_preprocessing mu_oracle_quality_function",
)

#: fatrop's options (fatrop 1.1 in the casadi wheel, those its casadi interface takes): numbers and
#: flags, none names a file or loads code
FATROP_PASSED = _names(
    # termination and output
    "tol tol_acceptable acceptable_iter max_iter constr_viol_tol compl_inf_tol print_level",
    # barrier parameter and initialization
    "mu_init mu_linear_decrease_factor mu_superlinear_decrease_power mu_allow_fast_monotone_decrease",
    "barrier_tol_factor bound_push bound_frac tau_min lam_max bound_mult_reset_treshold",
    "constr_mult_reset_treshold",
    # line search and filter
    "alpha_min_frac alpha_red_factor eta_phi gamma_phi gamma_theta s_phi s_theta theta_max theta_min",
    "theta_max_fact theta_min_fact tiny_step_tol tiny_step_y_tol obj_max_incr max_soc kappa_soc",
    "max_filter_resets filter_reset_trigger watchdog_shortened_iter_trigger watchdog_trial_iter_max",
    "max_soft_resto_iters resto_failure_feasibility_treshold",
    # regularization and the Riccati solver's own settings
    "delta_w0 delta_wmin delta_c_stripe kappa_c kappa_wmin kappa_wplus kappa_wplusem",
    "linsol_diagnostic linsol_increased_accuracy linsol_it_ref linsol_lu_fact_tol linsol_perturbed_mode",
    "linsol_perturbed_mode_param",
)

#: a word value: no space, quote or `=` with which an nl-file solver's command line could be given
#: another option, and no path separator
_WORD = re.compile(r"[A-Za-z0-9_.+-]*")


def refused_option(options: dict, passed: frozenset[str]) -> str | None:
    """Why an option of `options` may not pass through to the solver, in words, or None."""
    for name, value in options.items():
        if name in IPOPT_REFUSED:
            return f"{name} is refused: {IPOPT_REFUSED[name]}"
        if name not in passed:
            return (
                f"{name!r} is not among the solver options passed through "
                "(see docs/configuration.md, 'Solver options passed through')"
            )
        if isinstance(value, str) and not _WORD.fullmatch(value):
            return f"{name} = {value!r}: a text value is one word (letters, digits, '_', '.', '+', '-')"
        if isinstance(value, float) and not math.isfinite(value):  # Ipopt fails every solve, or ignores it
            return (
                f"{name} = {value}: a number passed through must be finite (for no limit, Ipopt takes 1e20)"
            )
    return None
