"""The solve command's start of JAX: the CPU device count and the processes, set before its backend starts."""

from __future__ import annotations

__all__ = ["start_jax"]


def start_jax(ap, args) -> None:
    """Device count and multi-process set-up: both must happen before JAX starts its backend."""
    import jax

    if args.cpu_devices:
        jax.config.update("jax_num_cpu_devices", args.cpu_devices)
    explicit = (args.coordinator, args.num_processes, args.process_id)
    if any(v is not None for v in explicit) and not all(v is not None for v in explicit):
        ap.error("--coordinator, --num-processes and --process-id go together")
    if args.distributed or args.coordinator:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU collectives across processes
        try:
            if args.coordinator:
                jax.distributed.initialize(args.coordinator, num_processes=args.num_processes,
                                           process_id=args.process_id)
            else:
                jax.distributed.initialize()  # the cluster's own variables (SLURM, Open MPI, cloud TPU, ...)
        except (RuntimeError, ValueError) as exc:
            ap.fail(f"jax.distributed.initialize failed: {str(exc).splitlines()[0]}")
