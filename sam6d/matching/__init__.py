"""From descriptors to instances: ISM scores, instance selection, pose de-duplication."""
