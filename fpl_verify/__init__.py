"""fpl-verify: formal policy learning from MPC demonstrations, with proofs.

The components follow the paper (Ravanbakhsh, Sankaranarayanan, Seshia,
"Formal Policy Learning from Demonstrations for Reachability Properties"):

* :mod:`fpl_verify.problem`       the symbolic plant, sets and MPC settings
* :mod:`fpl_verify.basis`         linear-in-parameters policies
* :mod:`fpl_verify.files`         strict, schema-checked problem and policy files
* :mod:`fpl_verify.falsifier`     random and adversarial simulation (eq. opt-falsifier)
* :mod:`fpl_verify.demonstrator`  the casadi MPC, grad V* and U_lambda (eq. U-extraction)
* :mod:`fpl_verify.learner`       MVE centre of the parameter polytope (Theorem 2)
* :mod:`fpl_verify.loop`          the counterexample-guided iteration
* :mod:`fpl_verify.verifier`      Lyapunov certificates, proven by :mod:`fpl_verify.solvers`
"""

__version__ = "0.1.0"
