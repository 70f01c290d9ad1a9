"""navloc web service: drives, uploads, jobs and guidance over HTTP."""
